"""The model contract between export and serving: one JSON file beside each ONNX file.

Torch-free on purpose: the service validates manifests with this same class.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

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
    # The network without its full-resolution stage, for runtimes that run the stage natively
    # (onnx_runner.StereoRuntime on CPU): {"file", "sha256", "stage"}; the stage's settings are
    # ``config``'s. None: only the full graph (``file``) exists.
    stage_graph: dict[str, Any] | None = None
    # The wide-range pass the runtime adds (dbstereo/runtime/wide_range.py): the same graph on the
    # pair at half resolution, merged where the full pass fails on near surfaces;
    # {"trust_full_below_px", "tolerance_px", "scale"}. None: one pass at full resolution.
    wide_range: dict[str, Any] | None = None

    @property
    def input_names(self) -> list[str]:
        return [i["name"] for i in self.inputs]

    @property
    def output_names(self) -> list[str]:
        """The graph outputs the runtime fetches, disparity first."""
        return [self.output["name"]] + ([self.confidence_output["name"]] if self.confidence_output else [])

    @property
    def value_range(self) -> tuple[float, float]:
        lo, hi = self.inputs[0].get("value_range", [0.0, 1.0])
        return float(lo), float(hi)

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
