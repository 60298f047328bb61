"""The one runtime that executes a model folder's pipeline (pipeline.py), for the service,
``dbstereo evaluate`` and the benches alike.

The order is the same on every provider: the ``network`` block on the pair (its views smoothed
first where the manifest has a ``network_view_sigma``; at two phases of its grid, merged, where
the profile runs ``network_phases`` 2: grid_phases.py); where the manifest
has a wide-range pass, the network again at half resolution (refined first where ``refine_half``,
by the ``half_stage`` block where the pipeline has one, else the stage), merged into the full
answer (wide_range.py); then the ``stage`` block once, on the merged map. A quality profile
(profiles.py) may run the network on views downsampled 2x, leave the wide-range pass out or gate
it, refine with another stage block (or none), and end with a left-right check (the mirrored
pair through the same blocks: left_right.py); ``balanced`` is the order above. Only the
implementation of each block depends on the provider (``choose``): native steps on the CPU
provider, where graphs of elementwise full-resolution work are bound by memory traffic, graphs
on GPU providers, where they are cheap. Both compute the same function (tests/test_pipeline.py
holds them together on the real rig's and Middlebury's pairs).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..manifest import Manifest
from . import registry
from .grid_phases import PHASE_SHIFT, merge_phases, moved, moved_back
from .left_right import LEFT_RIGHT_THRESHOLD, checked, mirrored_back, mirrored_pair
from .pipeline import BLOCK_OUTPUTS, Block, Pipeline, Step
from .profiles import DEFAULT_QUALITY, Profile
from .sessions import batch_splits, check_io, make_session, run_feeds, verify_files
from .sgbm_fallback import with_fallback
from .view_smoothing import smooth_batch
from .views import pad_to, padded_size, prepare_views
from .wide_range import WideRange, downsample_views, merge, upsample

CPU = "CPUExecutionProvider"


def first_provider(providers: list | None) -> str:
    first = providers[0] if providers else CPU
    return first[0] if isinstance(first, tuple) else first


def choose(name: str, block: Block, providers: list | None, native: bool | None) -> str:
    """Which implementation of block ``name`` runs.

    ``native`` True/False forces one for every block (False: the graph where a block has one, as
    on a host without numba). None: where numba is installed, the stage natively on every
    provider (its argmin over hypotheses flips at near ties when its sums run in another order,
    so the graph stage differs from the native one on 0.1-0.2 % of a rig pair's pixels, and the
    wide-range pass compounds that: one implementation everywhere gives one answer everywhere),
    and the network natively on the CPU provider, as its graph on the others (the two agree to
    about 1e-4 px). A block with one implementation runs that one."""
    impls = block.implementations()
    if native is True:
        if "native" not in impls:
            raise ValueError(f"block {name!r} has no native implementation")
        return "native"
    if native is False:
        return "graph" if "graph" in impls else "native"
    can_native = "native" in impls and registry.supported()
    if name == "network" and first_provider(providers) != CPU and "graph" in impls:
        return "graph"
    if can_native:
        return "native"
    if "graph" in impls:
        return "graph"
    raise ValueError(f"block {name!r} runs only natively, and numba is not installed")


def plan(pipeline: Pipeline, providers: list | None, native: bool | None = None) -> dict[str, str]:
    """Each block's implementation for these providers (``choose``)."""
    return {name: choose(name, block, providers, native) for name, block in pipeline.blocks().items()}


class _Graph:
    """A graph step: its session, run on the step's feeds by name."""

    def __init__(self, step: Step, model_dir: Path, providers: list | None, intra_threads: int) -> None:
        assert step.graph is not None
        self.session = make_session(model_dir / step.graph, providers, intra_threads)
        self.outputs = list(step.outputs)
        check_io(self.session, step.graph, list(step.inputs), self.outputs)

    def __call__(self, feeds: dict[str, np.ndarray], run_options=None, split: bool = True) -> dict[str, np.ndarray]:
        return dict(zip(self.outputs, run_feeds(self.session, feeds, self.outputs, run_options, split), strict=True))


class _Native:
    def __init__(self, step: Step) -> None:
        assert step.native is not None
        self.impl = registry.build(step.native, step.params)
        if sorted(step.inputs) != sorted(self.impl.inputs) or not set(step.outputs) <= set(self.impl.outputs):
            raise ValueError(f"step {step.name!r}: {step.native} takes {list(self.impl.inputs)} and gives "
                             f"{list(self.impl.outputs)}; the manifest wires {list(step.inputs)} -> {list(step.outputs)}")

    def __call__(self, feeds: dict[str, np.ndarray], run_options=None, split: bool = True) -> dict[str, np.ndarray]:
        return self.impl(feeds)


class StereoRuntime:
    """One model folder ready to run batches of padded pairs through its pipeline."""

    def __init__(self, model_dir: str | Path, providers: list | None = None, intra_threads: int = 0,
                 native: bool | None = None, wide_range: bool = True,
                 implementations: dict[str, str] | None = None) -> None:
        """``implementations`` overrides ``plan``'s choice per block (``{"network": "graph"}``
        runs on CPU what GPU providers run)."""
        model_dir = Path(model_dir)
        if model_dir.suffix == ".onnx":
            model_dir = model_dir.parent
        self.manifest = manifest = Manifest.read(model_dir / "model.json")
        self.pipeline = manifest.resolved_pipeline()
        verify_files(model_dir, {manifest.file: manifest.sha256, **self.pipeline.graph_files()})
        self.implementations = {**plan(self.pipeline, providers, native), **(implementations or {})}
        self.blocks: dict[str, list[tuple[Step, _Graph | _Native]]] = {}
        for name, kind in self.implementations.items():
            block = getattr(self.pipeline, name)
            if kind not in block.implementations():
                raise ValueError(f"block {name!r} has no {kind} implementation")
            steps = block.implementations()[kind]
            if kind == "native" or any(s.native for s in steps):
                from .native import set_threads

                set_threads(intra_threads)
            self.blocks[name] = [(s, _Graph(s, model_dir, providers, intra_threads) if s.graph else _Native(s))
                                 for s in steps]
        self.providers = (self.blocks["network"][0][1].session.get_providers()
                          if isinstance(self.blocks["network"][0][1], _Graph) else [CPU])
        self.outputs = list(BLOCK_OUTPUTS["network"][: 2 if manifest.has_confidence else 1])
        # The manifest's wide-range pass (wide_range.py), unless the caller turns it off.
        self.wide_range = (WideRange.from_manifest(manifest.wide_range)
                           if wide_range and manifest.wide_range is not None else None)
        self.last_half_pass = False  # whether the last run ran the wide-range pass (its gate)
        self.profiles = manifest.resolved_profiles()

    def profile(self, quality: str | None) -> Profile:
        """The profile a quality names (None: balanced); ValueError names the ones offered."""
        name = quality or DEFAULT_QUALITY
        if name not in self.profiles:
            raise ValueError(f"model {self.manifest.name!r} offers quality {sorted(self.profiles)}, not {name!r}")
        return self.profiles[name]

    @property
    def reach(self) -> int:
        """The widest disparity the pipeline answers: the manifest's, times the wide-range pass's
        scale where it has one (its downsampled network reaches that much farther)."""
        return self.manifest.max_disparity * (self.wide_range.scale if self.wide_range is not None else 1)

    def wide_range_for(self, profile: Profile) -> WideRange | None:
        """The wide-range pass a profile runs: the manifest's, the manifest's with the default
        gate, or none (also none where the caller turned the pass off)."""
        if self.wide_range is None or profile.wide_range == "off":
            return None
        if profile.wide_range == "gated" and self.wide_range.gate_px is None:
            gated = WideRange.for_max_disparity(self.manifest.max_disparity, gated=True)
            return replace(self.wide_range, gate_px=gated.gate_px, gate_share=gated.gate_share)
        return self.wide_range

    @property
    def implementation(self) -> str:
        """Where the full-resolution stage runs ("native" or "graph"; the network's where the
        model has no stage block)."""
        return self.implementations.get("stage", self.implementations["network"])

    def block(self, name: str, values: dict[str, np.ndarray], run_options=None, split: bool = True
              ) -> dict[str, np.ndarray]:
        """Run one block's steps on ``values``: every value its steps produce, by name."""
        env = dict(values)
        for step, run in self.blocks[name]:
            results = run({k: env[v] for k, v in step.inputs.items()}, run_options, split)
            for own, value in step.outputs.items():
                env[value] = results[own]
        return env

    def network(self, left: np.ndarray, right: np.ndarray, run_options=None, split: bool = True,
                phases: int = 1) -> list[np.ndarray]:
        """(B, 3, H, W) padded views -> the network's [disparity, confidence?], before the stage;
        with ``phases`` 2, the views and the views moved by ``PHASE_SHIFT`` as one batch, the
        second answer moved back and the two merged (grid_phases.py)."""
        if phases == 1:
            env = self.block("network", {"left": left, "right": right}, run_options, split)
            return [env[n] for n in self.outputs]
        dy, dx = PHASE_SHIFT
        both = self.network(np.concatenate([left, moved(left, dy, dx)]),
                            np.concatenate([right, moved(right, dy, dx)]), run_options, split)
        b = left.shape[0]
        return merge_phases([o[:b] for o in both], [moved_back(o[b:], dy, dx) for o in both])

    def phases_for(self, profile: Profile) -> int:
        """The grid phases a profile runs the network at: its own, else the manifest's."""
        return profile.network_phases or self.manifest.network_phases

    def refine(self, disp: np.ndarray, left: np.ndarray, right: np.ndarray, run_options=None,
               split: bool = True, block: str = "stage") -> np.ndarray:
        """The stage block (or ``half_stage``, falling back to the stage where the pipeline has
        none) on (B, H, W) disparity; unchanged where the model has no stage."""
        if block not in self.blocks:
            block = "stage"
        if block not in self.blocks:
            return disp
        return self.block(block, {"disparity": disp, "left": left, "right": right}, run_options, split)["disparity"]

    def run(self, left: np.ndarray, right: np.ndarray, run_options=None, split: bool | None = None,
            quality: str | None = None, wide_range: bool = True) -> list[np.ndarray]:
        """(B, 3, H, W) float32 padded views -> [disparity, confidence?], each (B, H, W) float32,
        as the quality's profile runs them (``balanced``: the network, the wide-range pass merged
        in where the manifest has one and its gate lets it run (``last_half_pass`` says whether
        it did), then the stage; where the profile has ``left_right``, the check after it, and
        where it has ``sgbm_fallback``, SGBM's answer on the unsure pixels last).
        ``wide_range`` False leaves the pass out of this run."""
        profile = self.profile(quality)
        split = batch_splits(self.providers) if split is None else split
        outs = self._run_profile(left, right, profile, run_options, split, wide_range)
        if profile.left_right:
            outs = self._left_right(outs, left, right, profile, run_options, split, wide_range)
        if profile.sgbm_fallback:  # the manifest has a confidence output (Manifest refuses it otherwise)
            outs[0] = with_fallback(outs[0], outs[1], left, right, self.reach, self.manifest.value_range)[0]
        return outs

    def _run_profile(self, left: np.ndarray, right: np.ndarray, profile: Profile, run_options, split: bool,
                     wide_range: bool) -> list[np.ndarray]:
        """The profile's blocks on the pair, before any left-right check."""
        if profile.network_resolution == "half":
            self.last_half_pass = False
            return self._run_half(left, right, profile, run_options, split)
        phases = self.phases_for(profile)
        outs = self.network(*self.network_views(left, right), run_options, split, phases)
        wide = self.wide_range_for(profile) if wide_range else None
        self.last_half_pass = wide is not None and wide.wanted(outs[0])
        if wide is not None and self.last_half_pass:
            small = half_views(left, right, self.manifest.divisor)
            half = self.network(small[0], small[1], run_options, split, phases)
            if wide.refine_half:
                half[0] = self.refine(half[0], small[0], small[1], run_options, split, block="half_stage")
            h, w = left.shape[2] // 2, left.shape[3] // 2
            outs = merge(outs, [o[:, :h, :w] for o in half], wide)
        if profile.stage is not None:
            outs[0] = self.refine(outs[0], left, right, run_options, split, block=profile.stage)
        return outs

    def _left_right(self, outs: list[np.ndarray], left: np.ndarray, right: np.ndarray, profile: Profile,
                    run_options, split: bool, wide_range: bool) -> list[np.ndarray]:
        """The left-right check (left_right.py): the mirrored pair through the same profile, then
        the left answer's occluded pixels filled from the background, their confidence 0."""
        ran_half_pass = self.last_half_pass  # the left answer's, which the mirrored run would overwrite
        mirrored = self._run_profile(*mirrored_pair(left, right), profile, run_options, split, wide_range)
        self.last_half_pass = ran_half_pass
        disp, conf, _ = checked(outs[0], mirrored_back(mirrored[0]), LEFT_RIGHT_THRESHOLD,
                                outs[1] if len(outs) > 1 else None)
        return [disp] if conf is None else [disp, conf]

    def network_views(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The views the network's pass at the working resolution sees: smoothed by the
        manifest's ``network_view_sigma`` (none at 0). Only that pass: the half-resolution views
        are 2x2 means, smooth already, and the stage matches on the views as they are."""
        sigma = self.manifest.network_view_sigma
        return smooth_batch(left, sigma), smooth_batch(right, sigma)

    def _run_half(self, left: np.ndarray, right: np.ndarray, profile: Profile, run_options, split: bool
                  ) -> list[np.ndarray]:
        """The network on views downsampled 2x, refined at that resolution or after the answer is
        upsampled to the views' (disparity scaled by 2)."""
        small = half_views(left, right, self.manifest.divisor)
        outs = self.network(small[0], small[1], run_options, split, self.phases_for(profile))
        if profile.stage is not None and profile.stage_resolution == "network":
            outs[0] = self.refine(outs[0], small[0], small[1], run_options, split, block=profile.stage)
        height, width = left.shape[2:]
        h, w = height // 2, width // 2
        outs = [upsample(np.ascontiguousarray(o[:, :h, :w]), height, width) for o in outs]
        outs[0] *= np.float32(width / w)
        if profile.stage is not None and profile.stage_resolution == "full":
            outs[0] = self.refine(outs[0], left, right, run_options, split, block=profile.stage)
        return outs


def half_views(left: np.ndarray, right: np.ndarray, divisor: int) -> list[np.ndarray]:
    """(B, 3, H, W) padded views (even H, W) -> the same downsampled 2x, padded to the divisor."""
    ph, pw = padded_size(left.shape[2] // 2, left.shape[3] // 2, divisor)
    return [np.stack([pad_to(v, ph, pw) for v in downsample_views(views)]) for views in (left, right)]


class OnnxStereo(StereoRuntime):
    """A model directory ready to predict one pair at a time."""

    def predict(self, left: np.ndarray, right: np.ndarray, quality: str | None = None) -> np.ndarray:
        """left, right: (H, W[, C]) images -> (H, W) float32 disparity in pixels."""
        return self.predict_all(left, right, quality)[0]

    def predict_all(self, left: np.ndarray, right: np.ndarray, quality: str | None = None
                    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(disparity, confidence or None), each (H, W) float32."""
        lt, rt, (h, w) = prepare_views(left, right, self.manifest.divisor, self.manifest.value_range)
        outs = self.run(lt[None], rt[None], quality=quality)
        disp = outs[0][0, :h, :w]
        return disp, (outs[1][0, :h, :w] if len(outs) > 1 else None)
