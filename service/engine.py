"""The inference engine: loaded models, one micro-batcher and one dedicated inference thread
pool per model, a small codec pool for decode/encode, warm-up and readiness."""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from dbstereo.runtime.profiles import DEFAULT_QUALITY
from dbstereo.runtime.sessions import batch_splits
from dbstereo.runtime.views import padded_size
from dbstereo.shapes import parse_hw

from .admission import PixelBudget
from .arena_policy import ArenaPolicy
from .batcher import MicroBatcher
from .cpu import available_cpus
from .metrics import Metrics
from .model_store import LoadedModel, Variant, load_store
from .rigs import Rigs
from .settings import Settings

log = logging.getLogger("dbstereo.service")

GPU_MAX_BATCH = 4


class Engine:
    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.settings, self.metrics = settings, metrics
        self.threads = settings.intra_op_threads or available_cpus()
        self.models: dict[str, LoadedModel] = {}
        self.failures: dict[str, str] = {}
        self.batchers: dict[str, MicroBatcher] = {}
        self.admission: dict[str, PixelBudget] = {}
        self._executors: dict[str, ThreadPoolExecutor] = {}
        self.codec_pool = ThreadPoolExecutor(settings.codec_threads, thread_name_prefix="codec")
        # /v1/rectify (no model runs) has a thread and a pixel budget of its own: 24 concurrent
        # 4096x3072 rectifications on the codec pool starved a 640x480 disparity into a 504.
        self.rectify_pool = ThreadPoolExecutor(1, thread_name_prefix="rectify")
        self.rectify_admission = PixelBudget("rectify", settings.max_queued_pixels, settings.retry_after_s)
        self.rigs = Rigs(settings.rigs_dir, settings.rectify_cache_bytes)
        metrics.rectify_cache_bytes.set_function(lambda: self.rigs.cache.nbytes)
        self.draining = False
        self.started = False
        self.streams: set = set()  # open stream sessions (streams.py); drained with the service

    def max_batch(self, model: LoadedModel) -> int:
        """The setting, or where it is unset: 1 where the provider runs each pair of a batch alone
        (CPU: ``runtime.sessions.batch_splits``), 4 where it runs the batch whole (GPU)."""
        if self.settings.max_batch is not None:
            return self.settings.max_batch
        return 1 if batch_splits(model.providers_active) else GPU_MAX_BATCH

    async def start(self) -> None:
        s = self.settings
        self.models, self.failures = await asyncio.to_thread(
            load_store, s.model_store, s.providers, self.threads, s.tensorrt_cache_dir, s.wide_range
        )
        for name, model in self.models.items():
            ex = ThreadPoolExecutor(s.engine_slots, thread_name_prefix=f"infer-{name}")
            self._executors[name] = ex
            b = MicroBatcher(
                name, model.run, ex, max_batch=self.max_batch(model), max_batch_pixels=s.max_batch_pixels,
                max_wait_ms=s.max_wait_ms, queue_size=s.queue_size, slots=s.engine_slots,
                on_batch=self._observer(name), on_depth=self.metrics.queue_depth.labels(name).set,
                new_control=model.new_run_options,
            )
            self.admission[name] = PixelBudget(name, s.max_queued_pixels, s.retry_after_s)
            b.start()
            self.batchers[name] = b
            for provider in model.providers_active:
                self.metrics.provider.labels(name, provider, str(int(model.fallback))).set(1)
            if model.fallback:
                log.warning("%s: requested %s, running on %s", name, model.providers_requested,
                            model.providers_active)
        for name, model in self.models.items():
            try:
                await asyncio.get_running_loop().run_in_executor(self._executors[name], self._warm_up, model)
                model.warmed = True
            except Exception as e:  # noqa: BLE001
                self.failures[name] = f"warm-up failed: {e}"
                log.error("%s warm-up failed: %s", name, e)
        self.started = True
        self.metrics.ready.set(int(self.ready))

    def warmup_sizes(self) -> list[tuple[int, int]]:
        """(H, W) run once per model before ready: the settings' shapes and every rig's image
        size (its frames are what this service will be sent), each once."""
        sizes = [parse_hw(text) for text in self.settings.warmup_shapes]
        sizes += [(cal.image_size[1], cal.image_size[0]) for cal in self.rigs.by_name.values()]
        return list(dict.fromkeys(sizes))

    def _warm_up(self, model: LoadedModel) -> None:
        d = model.manifest.divisor
        shapes = list(dict.fromkeys(padded_size(h, w, d) for h, w in self.warmup_sizes()))
        for h, w in shapes:
            x = np.zeros((1, 3, h, w), np.float32)
            model.run(x, x)
        # Every other profile once, at the first size: its first request pays no first-run cost.
        first = np.zeros((1, 3, *shapes[0]), np.float32)
        for quality in model.runtime.profiles:
            if quality != DEFAULT_QUALITY:
                model.run(first, first, variant=Variant(quality))
        most = padded_size(*parse_hw(self.settings.arena_adopt_max_shape), d)
        model.arena = ArenaPolicy(max(h * w for h, w in shapes), self.settings.arena_adopt_after, most[0] * most[1])

    def _observer(self, name: str):
        def observe(size: int, seconds: float, waits: list[float]) -> None:
            self.metrics.batch_size.labels(name).observe(size)
            self.metrics.inference_seconds.labels(name).observe(seconds)
            for w in waits:
                self.metrics.queue_seconds.labels(name).observe(w)
        return observe

    @property
    def serving(self) -> bool:
        """Inference is possible: the default model is loaded and warm. While draining the
        service still serves (nothing a load balancer sends in the drain window is lost)."""
        m = self.models.get(self.settings.default_model)
        return self.started and m is not None and m.warmed

    @property
    def ready(self) -> bool:
        """Readiness for the load balancer: serving and not draining."""
        return self.serving and not self.draining

    def not_ready_reason(self) -> str:
        if self.draining:
            return "draining: the service is shutting down"
        if not self.started:
            return "models are still loading"
        name = self.settings.default_model
        if name in self.failures:
            return f"default model {name!r} failed: {self.failures[name]}"
        if name not in self.models:
            return f"default model {name!r} is not in the model store {self.settings.model_store}"
        return f"default model {name!r} is not warmed up"

    def start_draining(self) -> None:
        """Readiness 503 at once; each stream answers what it received, then closes with 1012."""
        self.draining = True
        self.metrics.ready.set(0)
        for session in list(self.streams):
            session.drain.set()

    async def stop(self) -> None:
        """After uvicorn's graceful period: nothing may hold the process any longer, so running
        batches are stopped rather than awaited (their requests have been answered or cut)."""
        self.start_draining()
        for b in self.batchers.values():
            await b.stop(terminate=True)
        for ex in self._executors.values():
            ex.shutdown(wait=True)
        self.codec_pool.shutdown(wait=True)
        self.rectify_pool.shutdown(wait=True)
