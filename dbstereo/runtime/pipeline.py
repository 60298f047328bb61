"""The typed pipeline a model folder's manifest describes: named blocks, each with one or more
implementations, each implementation a list of named steps with named inputs and outputs.

Why: the runtime used to be assembled from whichever keys of a free-form ``stage_graph`` dict
existed, with feeds wired by position, and GPU providers ran another function than the CPU (the
stage inside the graph, so each pass refined before the wide-range merge). Here the order is
fixed for every provider (``network`` -> wide-range merge -> ``stage``, executor.py) and only the
implementation of a block changes: ``native`` (the stage-free graphs with numba kernels between
them, registry.py) or ``graph`` (one ONNX graph per block, for providers where a graph is fast),
as RAFT-Stereo switches between implementations of its correlation and Triton's ensembles list
their steps. Torch-free: the service validates manifests with these classes.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, model_validator

Implementation = Literal["native", "graph"]

# What each block takes from the pipeline's values and gives back (confidence only where the
# model has one).
_STAGE_IO = ("disparity", "left", "right")
BLOCK_INPUTS = {"network": ("left", "right"), "stage": _STAGE_IO, "half_stage": _STAGE_IO, "deep_stage": _STAGE_IO}
BLOCK_OUTPUTS = {"network": ("disparity", "confidence"), "stage": ("disparity",), "half_stage": ("disparity",),
                 "deep_stage": ("disparity",)}
BLOCKS = tuple(BLOCK_INPUTS)


class Step(BaseModel):
    """One graph (``graph``: a file of the folder, with its sha256) or one native kernel
    (``native``: a name in registry.NATIVE, with ``params``). ``inputs`` maps the step's own
    input names (the graph's, the kernel's) to pipeline values; ``outputs`` maps its output names
    to the values they become."""

    model_config = ConfigDict(extra="forbid")

    name: str
    graph: str | None = None
    sha256: str | None = None
    native: str | None = None
    params: dict[str, Any] = {}
    inputs: dict[str, str]
    outputs: dict[str, str]

    @model_validator(mode="after")
    def _one_kind(self) -> Step:
        if (self.graph is None) == (self.native is None):
            raise ValueError(f"step {self.name!r}: exactly one of graph or native")
        if self.graph is not None and self.sha256 is None:
            raise ValueError(f"step {self.name!r}: a graph step needs its file's sha256")
        return self


class Block(BaseModel):
    """A block's implementations; the executor picks one per provider (executor.choose)."""

    model_config = ConfigDict(extra="forbid")

    native: list[Step] | None = None
    graph: list[Step] | None = None

    def implementations(self) -> dict[str, list[Step]]:
        return {k: v for k, v in (("native", self.native), ("graph", self.graph)) if v}


class Pipeline(BaseModel):
    """``network`` (left, right -> disparity[, confidence], before any full-resolution stage)
    and, where the model has one, ``stage`` (disparity, left, right -> disparity).
    ``half_stage``, where present, refines the wide-range pass's half-resolution answer instead
    of ``stage`` (wide_range.py): the same stage with fewer propagation rounds. Two rounds there
    let a near tie at half resolution flip a whole patch that the merge hands to the full
    stage, which spreads it (on the rig's pairs, float rounding alone moved up to 0.68 % of the
    pixels by more than 0.5 px; one round, 0.23 %, and the rig's corners no worse).
    ``deep_stage``, where present, is the same stage with more rounds, for the ``best`` profile
    (profiles.py): better on every validation set, but its native and graph implementations
    part on more near ties than the default's."""

    model_config = ConfigDict(extra="forbid")

    network: Block
    stage: Block | None = None
    half_stage: Block | None = None
    deep_stage: Block | None = None

    def blocks(self) -> dict[str, Block]:
        """The blocks present, by name, in the order they are planned."""
        return {name: getattr(self, name) for name in BLOCKS if getattr(self, name) is not None}

    @model_validator(mode="after")
    def _wired(self) -> Pipeline:
        for extra in ("half_stage", "deep_stage"):
            if getattr(self, extra) is not None and self.stage is None:
                raise ValueError(f"a {extra} needs a stage")
        for block_name in BLOCKS:
            block = getattr(self, block_name)
            if block is None:
                continue
            if not block.implementations():
                raise ValueError(f"block {block_name!r} has no implementation")
            for kind, steps in block.implementations().items():
                check_wiring(block_name, kind, steps)
        return self

    def graph_files(self) -> dict[str, str]:
        """Every graph file any implementation names, with its sha256."""
        files: dict[str, str] = {}
        for block in self.blocks().values():
            for steps in block.implementations().values():
                for step in steps:
                    if step.graph is not None and step.sha256 is not None:
                        files[step.graph] = step.sha256
        return files


def check_wiring(block: str, kind: str, steps: list[Step]) -> None:
    """Every step's inputs exist when it runs, and the block ends with its outputs (disparity
    at least): a folder whose steps do not connect is refused at load, not at the first request."""
    have = set(BLOCK_INPUTS[block])
    for step in steps:
        missing = [v for v in step.inputs.values() if v not in have]
        if missing:
            raise ValueError(f"{block}.{kind}: step {step.name!r} reads {missing}, which no earlier step gives")
        have |= set(step.outputs.values())
    if "disparity" not in {v for s in steps for v in s.outputs.values()}:
        raise ValueError(f"{block}.{kind}: the steps give no disparity")


def _identity(*names: str) -> dict[str, str]:
    return {n: n for n in names}


def from_stage_graph(entry: dict[str, Any], config: dict[str, Any], file: str, sha256: str,
                     output_names: list[str]) -> Pipeline:
    """The pipeline of a folder written before pipelines existed, from its ``stage_graph`` entry:
    the stage-free graph(s) and native kernels as the network's native implementation, the
    guided stage natively; its full graph (``file``, stage inside) is no implementation of either
    block, so every provider runs the native steps (the same function everywhere)."""
    from .context_upsampler import GRAPH_OUTPUTS
    from .cost_volume import AGGREGATION_INPUTS

    steps: list[Step] = []
    first_outputs = list(entry.get("outputs", output_names))
    second = entry.get("aggregation")
    steps.append(Step(name="features" if second else "network", graph=entry["file"], sha256=entry["sha256"],
                      inputs=_identity("left", "right"), outputs=_identity(*first_outputs)))
    if second is not None:
        cv = entry["cost_volume"]
        steps.append(Step(name="cost_volume", native="cost_volume",
                          params={"groups": int(cv["groups"]), "candidates": int(cv["candidates"])},
                          inputs={"left": "left_groups", "right": "right_groups"}, outputs={"volume": "volume"}))
        names = list(second["inputs"])
        if names != list(AGGREGATION_INPUTS):
            raise ValueError(f"aggregation graph inputs {names}: expected {list(AGGREGATION_INPUTS)}")
        steps.append(Step(name="aggregation", graph=second["file"], sha256=second["sha256"],
                          inputs=_identity(*names), outputs=_identity(*second["outputs"])))
        if "regression" in entry:
            steps.append(Step(name="regression", native="windowed_regression",
                              params={"radius": int(entry["regression"]["radius"])}, inputs={"logits": "logits"},
                              outputs={"disparity": "disparity_quarter", "confidence": "confidence_quarter"}))
    produced = {v for s in steps for v in s.outputs.values()}
    if "disparity" not in produced and set(GRAPH_OUTPUTS) <= produced:
        steps.append(upsampler_step())
    stage = Block(native=[guided_stage_step(config)]) if entry.get("stage") == "guided" else None
    _ = file, sha256  # the full graph stays the folder's single-file export
    return Pipeline(network=Block(native=steps), stage=stage)


def from_full_graph(file: str, sha256: str, output_names: list[str]) -> Pipeline:
    """A folder with one graph only (stage, if any, inside): that graph is the network, no stage."""
    return Pipeline(network=Block(graph=[Step(name="network", graph=file, sha256=sha256,
                                              inputs=_identity("left", "right"), outputs=_identity(*output_names))]))


def upsampler_step() -> Step:
    return Step(name="upsampler", native="context_upsampler",
                inputs={"disparity": "disparity_quarter", "confidence": "confidence_quarter",
                        "features": "upsampler_features", "image": "upsampler_image"},
                outputs=_identity("disparity", "confidence"))


def guided_stage_params(config: dict[str, Any]) -> dict[str, Any]:
    """The guided stage's settings from a variant config (the ones the native kernels implement),
    as a step's params: ``StageSettings.from_config``, the one reading of those fields."""
    from dataclasses import asdict

    from .guided_settings import StageSettings

    params = asdict(StageSettings.from_config(config))
    params["steps"] = list(params["steps"])
    return params


def guided_stage_step(config: dict[str, Any]) -> Step:
    """The native guided stage of a variant config (a half_stage's or deep_stage's: the config
    with their own settings, net/export.py)."""
    params = guided_stage_params(config)
    return Step(name="guided_stage", native="guided_stage", params=params,
                inputs=_identity("disparity", "left", "right"), outputs=_identity("disparity"))
