"""The model contract between export and serving: one JSON file beside each ONNX file.

Torch-free on purpose: the service validates manifests with this same class.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .runtime.pipeline import Pipeline, from_full_graph, from_stage_graph
from .runtime.profiles import QUALITIES, Profile, standard_profiles

MANIFEST_SCHEMA = 1

# The second graph output, where a model has it (net/export.py, graph_rewrite.py).
CONFIDENCE_OUTPUT: dict[str, Any] = {
    "name": "confidence", "layout": "NHW", "dtype": "float32", "unit": "probability", "range": [0.0, 1.0],
    "definition": "probability mass of the 1/4-resolution regression window around the most likely "
                  "disparity, carried to full resolution by the context upsampler's convex weights",
}


class Manifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    schema_version: int = MANIFEST_SCHEMA
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]*$")
    version: str
    variant: str
    file: str = "model.onnx"
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    opset: int
    parameters: int
    divisor: int = Field(gt=0)
    max_disparity: int = Field(gt=0)
    inputs: list[dict[str, Any]]
    output: dict[str, Any]
    # A second graph output, per-pixel confidence in [0, 1]; None for models exported without it.
    confidence_output: dict[str, Any] | None = None
    config: dict[str, Any] = {}
    training: dict[str, Any] = {}
    metrics: dict[str, Any] = {}
    # Reduced-precision variants measured against this model (bench/quantize.py --card).
    quantization: dict[str, Any] = {}
    # What the runtime executes (runtime/pipeline.py): the network and the full-resolution stage,
    # each with its implementations (native steps, graphs). None in folders written before it:
    # ``resolved_pipeline`` derives theirs from ``stage_graph`` or ``file``.
    pipeline: Pipeline | None = None
    # Folders written before pipelines: the stage-free graph(s) and the native parts between them,
    # as a free-form entry ({"file", "sha256", "stage", ...}). Read, never written.
    stage_graph: dict[str, Any] | None = None
    # The wide-range pass the runtime adds (dbstereo/runtime/wide_range.py): the same graph on the
    # pair at half resolution, merged where the full pass fails on near surfaces;
    # {"trust_full_below_px", "tolerance_px", "scale"}. None: one pass at full resolution.
    wide_range: dict[str, Any] | None = None
    # The Gaussian (sigma, px) the runtime smooths both views with before the network's pass at
    # the working resolution (runtime/view_smoothing.py; the stage, the wide-range pass and the
    # ``fast`` profile's half-resolution pass see the views as they are). 0: none.
    network_view_sigma: float = Field(default=0.0, ge=0.0, le=3.0)
    # The phases of its 1/4 grid the runtime runs the network at (runtime/grid_phases.py): 1, the
    # views as they are; 2, also moved by half a cell, the answers merged by their confidence (a
    # profile may run another number). 1 in folders written before it.
    network_phases: int = Field(default=1, ge=1, le=2)
    # The qualities a request may ask for (runtime/profiles.py), each a way to run ``pipeline``
    # with what it measured. None in folders written before profiles: ``resolved_profiles``
    # derives theirs.
    profiles: dict[str, Profile] | None = None

    @model_validator(mode="after")
    def _profiles_named(self) -> Manifest:
        unknown = sorted(set(self.profiles or {}) - set(QUALITIES))
        if unknown:
            raise ValueError(f"profiles {unknown}: the qualities are {list(QUALITIES)}")
        if self.profiles is not None and "balanced" not in self.profiles:
            raise ValueError("profiles: a folder offers at least 'balanced'")
        phases = {self.network_phases, *(p.network_phases for p in (self.profiles or {}).values())}
        if 2 in phases and not self.has_confidence:
            raise ValueError("network_phases 2 merges the phases by their confidence: the model has no confidence output")
        if any(p.sgbm_fallback for p in (self.profiles or {}).values()) and not self.has_confidence:
            raise ValueError("sgbm_fallback takes SGBM's answer where the confidence is low: the model has no "
                             "confidence output")
        return self

    @property
    def input_names(self) -> list[str]:
        return [i["name"] for i in self.inputs]

    @property
    def has_confidence(self) -> bool:
        """Whether the graph has a confidence output (phase merging and the SGBM fallback need it)."""
        return self.confidence_output is not None

    @property
    def output_names(self) -> list[str]:
        """The graph outputs the runtime fetches, disparity first."""
        return [self.output["name"]] + ([self.confidence_output["name"]] if self.confidence_output else [])

    @property
    def value_range(self) -> tuple[float, float]:
        lo, hi = self.inputs[0].get("value_range", [0.0, 1.0])
        return float(lo), float(hi)

    def resolved_pipeline(self) -> Pipeline:
        """The pipeline the folder runs: its own, or one derived from an older folder's entries
        (the stage-free graphs with the native stage where the stage's settings are implemented
        natively, else the full graph alone)."""
        if self.pipeline is not None:
            return self.pipeline
        if self.stage_graph is not None:
            from .runtime.guided_settings import supports

            if self.stage_graph.get("stage") == "guided" and supports(self.config):
                return from_stage_graph(self.stage_graph, self.config, self.file, self.sha256, self.output_names)
        return from_full_graph(self.file, self.sha256, self.output_names)

    def resolved_profiles(self) -> dict[str, Profile]:
        """The folder's profiles, each checked against its pipeline: its own, or the standard ones."""
        pipeline = self.resolved_pipeline()
        profiles = (self.profiles if self.profiles is not None
                    else standard_profiles(pipeline, self.has_confidence))
        for name, profile in profiles.items():
            profile.check(name, pipeline)
        return profiles

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(self.model_dump(), indent=2) + "\n")

    @classmethod
    def read(cls, path: Path) -> Manifest:
        return cls.model_validate_json(Path(path).read_text())


def sha256_of(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
