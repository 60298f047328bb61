"""The model store: every ``NAME/model.onnx`` + ``NAME/model.json`` under one folder, each
checked against its manifest (schema, sha256, inputs) before it is served."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbstereo.manifest import Manifest
from dbstereo.runtime.executor import StereoRuntime

from .arena_policy import ArenaPolicy

log = logging.getLogger("dbstereo.service")


@dataclass(frozen=True)
class Variant:
    """How one batch runs: its quality profile (runtime/profiles.py; None: balanced) and whether
    the wide-range pass may run (a stream leaves it out while its last frame had nothing near)."""

    quality: str | None = None
    wide_range: bool = True


@dataclass
class LoadedModel:
    manifest: Manifest
    runtime: StereoRuntime  # its pipeline: graph sessions and native steps
    providers_requested: list[str]
    providers_active: list[str]
    warmed: bool = False
    # Which runs give their arena memory back (arena_policy.py); set by the warm-up. None: all
    # runs keep it (nothing was warmed up yet).
    arena: ArenaPolicy | None = None
    extra: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def fallback(self) -> bool:
        """A requested accelerator is not what runs (onnxruntime falls back to CPU silently)."""
        return self.providers_active[:1] != self.providers_requested[:1]

    def run(self, left: np.ndarray, right: np.ndarray, control: object = None, variant: Variant | None = None
            ) -> np.ndarray:
        """(B, 3, H, W) float32 pairs -> (B, K, H, W): disparity, then confidence where the model has
        it (K = len(manifest.output_names)). Called from the inference thread.

        ``control`` (an onnxruntime RunOptions from ``new_run_options``) lets another thread stop
        the run. A batch bigger than the sizes the arena policy keeps resident shrinks the memory
        arena afterwards, so one large request does not leave the process gigabytes bigger for
        good, while a camera's own size keeps its memory (arena_policy.py). On the CPU
        provider each pair runs alone (``runtime.sessions.batch_splits``): its answer is the same
        whatever shares its batch. ``variant``: how to run it (None: balanced, as the manifest says)."""
        import onnxruntime as ort

        opts = control if isinstance(control, ort.RunOptions) else None
        if self.arena is not None and self.arena.shrink_after(left.shape[0] * left.shape[2] * left.shape[3]):
            opts = opts or ort.RunOptions()
            opts.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
        v = variant or Variant()
        return np.stack(self.runtime.run(left, right, opts, quality=v.quality, wide_range=v.wide_range), axis=1)

    @staticmethod
    def new_run_options() -> object:
        import onnxruntime as ort

        return ort.RunOptions()

    def describe(self) -> dict:
        m = self.manifest
        return {
            "name": m.name, "version": m.version, "variant": m.variant, "max_disparity": m.max_disparity,
            "divisor": m.divisor, "parameters": m.parameters, "opset": m.opset,
            "providers": self.providers_active, "providers_requested": self.providers_requested,
            "provider_fallback": self.fallback, "ready": self.warmed, "metrics": m.metrics,
            "outputs": m.output_names, "stage": self.runtime.implementation,
            # Each pipeline block's implementation on these providers (dbstereo/runtime/executor.py).
            "implementations": self.runtime.implementations,
            "wide_range": self.runtime.wide_range.to_manifest() if self.runtime.wide_range else None,
            # The Gaussian the network's views are smoothed with (executor.py; 0: none).
            "network_view_sigma": m.network_view_sigma,
            # The phases of its grid the network runs at (runtime/grid_phases.py; profiles may differ).
            "network_phases": m.network_phases,
            "training": m.training,
            # The qualities a request may ask for (runtime/profiles.py): how each runs, what it measured.
            "profiles": {name: p.model_dump() for name, p in self.runtime.profiles.items()},
        }


def provider_options(providers: list[str], trt_cache: Path) -> list:
    import onnxruntime as ort

    available = set(ort.get_available_providers())
    chosen: list[str | tuple[str, dict[str, str]]] = []
    for p in providers:
        if p not in available:
            log.warning("execution provider %s is not available in this onnxruntime build", p)
            continue
        if p == "TensorrtExecutionProvider":
            trt_cache.mkdir(parents=True, exist_ok=True)
            chosen.append((p, {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(trt_cache)}))
        else:
            chosen.append(p)
    return chosen or ["CPUExecutionProvider"]


def load_model(folder: Path, providers: list[str], threads: int, trt_cache: Path, wide_range: bool = True
               ) -> LoadedModel:
    runtime = StereoRuntime(folder, provider_options(providers, trt_cache), threads, wide_range=wide_range)
    manifest = runtime.manifest
    if manifest.name != folder.name:
        raise ValueError(f"manifest name {manifest.name!r} differs from its folder {folder.name!r}")
    return LoadedModel(manifest, runtime, list(providers), list(runtime.providers))


def load_store(root: Path, providers: list[str], threads: int, trt_cache: Path, wide_range: bool = True
               ) -> tuple[dict[str, LoadedModel], dict[str, str]]:
    """(loaded models by name, load failures by folder name). A bad model never stops the rest."""
    models: dict[str, LoadedModel] = {}
    failures: dict[str, str] = {}
    if not root.is_dir():
        return models, {"<store>": f"model store {root} does not exist"}
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        if not (folder / "model.json").exists():
            continue
        try:
            model = load_model(folder, providers, threads, trt_cache, wide_range)
            models[model.name] = model
            log.info("loaded %s %s on %s", model.name, model.manifest.version, model.providers_active)
        except Exception as e:  # noqa: BLE001 - reported and left out, by design
            failures[folder.name] = f"{type(e).__name__}: {e}"
            log.error("model %s failed to load: %s", folder.name, failures[folder.name])
    return models, failures
