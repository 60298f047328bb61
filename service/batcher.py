"""Micro-batching policy, one batcher per model.

Requests queue by padded shape and run variant (a batch runs one profile, one way). When the engine
has a free slot the batcher takes the queue whose oldest request waited longest, with every
queued request of that queue up to
``max_batch`` pairs and ``max_batch_pixels``: on an idle engine that is at once; while another
batch runs (``engine_slots`` > 1) it waits at most ``max_wait_ms`` for the batch to fill. The
queue is bounded (full -> QueueFull).

The batcher settles every job's future: its result, DeadlineExceeded when the deadline passes
while queued, the run's error, or shutdown. The one thing a caller does is ``abandon`` a job it
no longer waits for (its deadline passed, its client left): the future is cancelled, a queued
job is then dropped before it reaches the session, and a running batch whose every job is
abandoned is told to stop (onnxruntime's ``RunOptions.terminate``).
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class QueueFull(Exception):
    pass


class DeadlineExceeded(Exception):
    pass


class ShuttingDown(Exception):
    pass


@dataclass
class Job:
    left: np.ndarray  # (3, H, W) float32, already padded to the divisor
    right: np.ndarray
    deadline: float  # time.monotonic() seconds
    future: asyncio.Future
    enqueued: float = field(default_factory=time.monotonic)
    started: float | None = None
    infer_seconds: float = 0.0
    batch: list[Job] | None = None  # set when the job's batch starts
    control: Any = None  # that batch's run control (``terminate`` stops it)
    # How it runs (model_store.Variant: the quality profile, the wide-range pass), opaque here:
    # jobs batch only with jobs of the same variant. None: the model's default.
    variant: Any = None

    @property
    def abandoned(self) -> bool:
        """The caller stopped waiting (deadline or disconnect)."""
        return self.future.cancelled()

    @property
    def shape(self) -> tuple[int, int]:
        return self.left.shape[1], self.left.shape[2]

    @property
    def key(self) -> QueueKey:
        """The queue it waits in: jobs batch together only with the same shape and variant."""
        return self.shape, self.variant


# (left, right, control, variant) -> disparity; ``control`` is what ``new_control`` made for the
# batch (an onnxruntime RunOptions in the engine): setting ``control.terminate = True`` stops the
# run; ``variant`` is the batch's jobs' (Job.variant).
RunBatch = Callable[[np.ndarray, np.ndarray, Any, Any], np.ndarray]
QueueKey = tuple[tuple[int, int], Any]


class _Control:
    terminate = False


class MicroBatcher:
    def __init__(self, name: str, run: RunBatch, executor: ThreadPoolExecutor, *, max_batch: int,
                 max_batch_pixels: int, max_wait_ms: float, queue_size: int, slots: int = 1,
                 on_batch: Callable[[int, float, list[float]], None] | None = None,
                 on_depth: Callable[[int], None] | None = None,
                 new_control: Callable[[], Any] = _Control) -> None:
        self.name, self._run_batch, self._executor = name, run, executor
        self._new_control = new_control
        self.max_batch, self.max_batch_pixels = max_batch, max_batch_pixels
        self.max_wait = max_wait_ms / 1000.0
        self.queue_size, self.slots = queue_size, slots
        self._on_batch, self._on_depth = on_batch, on_depth
        self._queues: dict[QueueKey, deque[Job]] = {}
        self._count = 0
        self._in_flight = 0
        self._wakeup: asyncio.Event | None = None
        self._slot_sem: asyncio.Semaphore | None = None
        self._task: asyncio.Task | None = None
        self._running: set[asyncio.Task] = set()
        self._batches: dict[asyncio.Task, list[Job]] = {}
        self.batches_run = 0
        self.batches_terminated = 0

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        self._wakeup = asyncio.Event()
        self._slot_sem = asyncio.Semaphore(self.slots)
        self._task = asyncio.create_task(self._loop(), name=f"batcher-{self.name}")

    async def stop(self, terminate: bool = False) -> None:
        """Start nothing new; finish running batches (or, with ``terminate``, stop them); fail
        anything still queued."""
        if self._task:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        if terminate:
            for batch in self._batches.values():
                batch[0].control.terminate = True
        if self._running:
            await asyncio.gather(*self._running, return_exceptions=True)
        for q in self._queues.values():
            for job in q:
                if not job.future.done():
                    job.future.set_exception(ShuttingDown("the service is shutting down"))
        self._queues.clear()
        self._set_count(0)

    @property
    def depth(self) -> int:
        return self._count

    @property
    def idle(self) -> bool:
        return self._count == 0 and self._in_flight == 0

    # -- submission ------------------------------------------------------------------------
    def submit(self, job: Job) -> asyncio.Future:
        if self._count >= self.queue_size:
            raise QueueFull(f"{self._count} pairs already queued for {self.name}")
        self._queues.setdefault(job.key, deque()).append(job)
        self._set_count(self._count + 1)
        assert self._wakeup is not None, "batcher not started"
        self._wakeup.set()
        return job.future

    def abandon(self, job: Job) -> None:
        """The caller no longer waits: cancel the future; stop the run if no one waits for it."""
        job.future.cancel()
        if job.batch is not None and all(j.abandoned for j in job.batch) and not job.control.terminate:
            job.control.terminate = True

    def _set_count(self, n: int) -> None:
        self._count = n
        if self._on_depth:
            self._on_depth(n)

    # -- policy ----------------------------------------------------------------------------
    def _oldest_key(self) -> QueueKey | None:
        heads = [(q[0].enqueued, key) for key, q in self._queues.items() if q]
        return min(heads, key=lambda head: head[0])[1] if heads else None

    def _full(self, key: QueueKey) -> bool:
        q = self._queues.get(key, ())
        (h, w), _ = key
        return len(q) >= self.max_batch or len(q) * h * w >= self.max_batch_pixels

    def _take(self) -> list[Job]:
        key = self._oldest_key()
        if key is None:
            return []
        shape = key[0]
        q = self._queues[key]
        now = time.monotonic()
        batch: list[Job] = []
        taken = 0
        while q and len(batch) < self.max_batch:
            job = q[0]
            if job.future.done() or now >= job.deadline:  # abandoned, or expired while queued
                q.popleft()
                taken += 1
                if not job.future.done():
                    job.future.set_exception(DeadlineExceeded("the request's deadline passed while it was queued"))
                continue
            if batch and (len(batch) + 1) * shape[0] * shape[1] > self.max_batch_pixels:
                break
            batch.append(q.popleft())
            taken += 1
        if not q:
            del self._queues[key]
        self._set_count(self._count - taken)
        return batch

    async def _loop(self) -> None:
        assert self._wakeup is not None and self._slot_sem is not None
        while True:
            await self._slot_sem.acquire()
            try:
                while self._count == 0:
                    self._wakeup.clear()
                    await self._wakeup.wait()
                if self._in_flight > 0 and self.max_wait > 0:
                    key = self._oldest_key()
                    until = self._queues[key][0].enqueued + self.max_wait if key else 0
                    while key and not self._full(key) and (left := until - time.monotonic()) > 0:
                        self._wakeup.clear()
                        try:
                            await asyncio.wait_for(self._wakeup.wait(), left)
                        except TimeoutError:
                            break
                batch = self._take()
            except BaseException:
                self._slot_sem.release()
                raise
            if not batch:
                self._slot_sem.release()
                continue
            self._in_flight += 1
            control = self._new_control()
            for job in batch:
                job.batch, job.control = batch, control
            task = asyncio.create_task(self._execute(batch))
            self._running.add(task)
            self._batches[task] = batch
            task.add_done_callback(self._forget)
            del batch, job  # this loop waits for the next batch: it must not hold the last one

    def _forget(self, task: asyncio.Task) -> None:
        self._running.discard(task)
        # job.batch is a cycle (job -> batch -> job) that holds every job's padded inputs and its
        # future's result: left to the cyclic collector, whose full passes are rare in a process
        # this size, they piled up (bench.soak: RSS doubled in 30 minutes). Broken here, they go
        # as soon as the request is answered.
        for job in self._batches.pop(task, ()):
            job.batch = None

    async def _execute(self, batch: list[Job]) -> None:
        assert self._slot_sem is not None
        try:
            start = time.monotonic()
            for job in batch:
                job.started = start
            loop = asyncio.get_running_loop()
            out, seconds = await loop.run_in_executor(self._executor, self._infer, batch)
            self.batches_run += 1
            if self._on_batch:
                self._on_batch(len(batch), seconds, [start - j.enqueued for j in batch])
            for job, disp in zip(batch, out, strict=True):
                job.infer_seconds = seconds
                if not job.future.done():
                    job.future.set_result(disp)
        except Exception as e:  # noqa: BLE001 - handed to every caller of the batch
            if batch[0].control.terminate:
                self.batches_terminated += 1
                e = ShuttingDown("inference was stopped") if not all(j.abandoned for j in batch) else e
            for job in batch:
                if not job.future.done():
                    job.future.set_exception(e)
        finally:
            self._in_flight -= 1
            self._slot_sem.release()

    def _infer(self, batch: list[Job]) -> tuple[np.ndarray, float]:
        left = np.stack([j.left for j in batch])
        right = np.stack([j.right for j in batch])
        t0 = time.perf_counter()
        out = self._run_batch(left, right, batch[0].control, batch[0].variant)
        return out, time.perf_counter() - t0
