"""The batching policy on its own, with a fake ``run`` that takes milliseconds: who is batched
with whom, what expires, what is dropped, and that every future is settled exactly once."""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from service.batcher import DeadlineExceeded, Job, MicroBatcher, QueueFull, ShuttingDown


@pytest.fixture
def anyio_backend():
    return "asyncio"


class FakeRun:
    """Records each batch's size and shape (and profile); the answer for a pair is its left view's mean."""

    def __init__(self, seconds: float = 0.01) -> None:
        self.seconds, self.batches, self.qualities, self.values = seconds, [], [], []

    def __call__(self, left, right, control, variant=None):
        self.batches.append((len(left), left.shape[2:]))
        self.qualities.append(variant)
        self.values.append([float(v) for v in left[:, 0, 0, 0]])
        time.sleep(self.seconds)
        return left.mean(axis=1)


def job(loop, h: int, w: int, value: float, deadline_s: float = 10.0, quality: str | None = None) -> Job:
    x = np.full((3, h, w), value, np.float32)
    return Job(x, x, time.monotonic() + deadline_s, loop.create_future(), variant=quality)


async def run_jobs(run: FakeRun, jobs_spec, **kw):
    loop = asyncio.get_running_loop()
    opts = {"max_batch": 4, "max_batch_pixels": 10**6, "max_wait_ms": 0, "queue_size": 64, **kw}
    with ThreadPoolExecutor(1) as ex:
        b = MicroBatcher("m", run, ex, **opts)
        b.start()
        jobs = [job(loop, *spec) for spec in jobs_spec]
        for j in jobs:
            b.submit(j)
        results = await asyncio.gather(*(j.future for j in jobs), return_exceptions=True)
        await b.stop()
    return jobs, results, b


@pytest.mark.anyio
async def test_same_shapes_share_batches_up_to_max_batch_and_answers_go_to_their_owner():
    run = FakeRun(seconds=0.05)
    specs = [(8, 8, float(i)) for i in range(6)] + [(16, 8, 100.0 + i) for i in range(3)]
    jobs, results, _ = await run_jobs(run, specs)
    for (_, _, value), res in zip(specs, results, strict=True):
        assert float(res.mean()) == value  # each caller got its own pair's answer
    assert all(size <= 4 for size, _ in run.batches)
    assert sum(size for size, _ in run.batches) == 9
    assert all(shape in ((8, 8), (16, 8)) for _, shape in run.batches)
    assert len(run.batches) < 9, "queued same-shape pairs should have been batched"


@pytest.mark.anyio
async def test_variants_never_share_a_batch_and_each_batch_runs_its_own():
    run = FakeRun(seconds=0.05)
    specs = [(8, 8, float(i), 10.0, ("fast", None, "best")[i % 3]) for i in range(9)]
    jobs, results, _ = await run_jobs(run, specs)
    for (_, _, value, _, _), res in zip(specs, results, strict=True):
        assert float(res.mean()) == value
    # Every batch holds the jobs of one profile, and runs that profile.
    profile_of = {float(i): specs[i][4] for i in range(9)}
    for values, quality in zip(run.values, run.qualities, strict=True):
        assert {profile_of[v] for v in values} == {quality}
    assert len(run.batches) < 9, "queued same-profile pairs should have been batched"


@pytest.mark.anyio
async def test_the_pixel_cap_splits_batches():
    run = FakeRun(seconds=0.02)
    _, results, _ = await run_jobs(run, [(8, 8, 1.0)] * 6, max_batch_pixels=2 * 64)
    assert not any(isinstance(r, Exception) for r in results)
    assert all(size <= 2 for size, _ in run.batches)


@pytest.mark.anyio
async def test_a_job_that_expires_while_queued_is_settled_with_deadline_exceeded_and_never_runs():
    run = FakeRun(seconds=0.2)
    jobs, results, _ = await run_jobs(run, [(8, 8, 1.0), (16, 16, 2.0, 0.05)])
    assert not isinstance(results[0], Exception)
    assert isinstance(results[1], DeadlineExceeded)
    assert [shape for _, shape in run.batches] == [(8, 8)], "the expired job reached the session"


@pytest.mark.anyio
async def test_an_abandoned_queued_job_is_dropped_and_its_future_is_only_cancelled():
    loop = asyncio.get_running_loop()
    run = FakeRun(seconds=0.2)
    with ThreadPoolExecutor(1) as ex:
        b = MicroBatcher("m", run, ex, max_batch=4, max_batch_pixels=10**6, max_wait_ms=0, queue_size=8)
        b.start()
        first, second = job(loop, 8, 8, 1.0), job(loop, 16, 16, 2.0)
        b.submit(first)
        await asyncio.sleep(0.02)  # first is running
        b.submit(second)
        b.abandon(second)
        await first.future
        await asyncio.sleep(0.05)
        await b.stop()
    assert second.future.cancelled() and b.depth == 0
    assert [shape for _, shape in run.batches] == [(8, 8)]


@pytest.mark.anyio
async def test_the_queue_bound_and_shutdown_settle_every_future():
    loop = asyncio.get_running_loop()
    run = FakeRun(seconds=0.3)
    with ThreadPoolExecutor(1) as ex:
        b = MicroBatcher("m", run, ex, max_batch=1, max_batch_pixels=10**6, max_wait_ms=0, queue_size=2)
        b.start()
        running, queued1, queued2 = (job(loop, 8, 8, float(i)) for i in range(3))
        b.submit(running)
        await asyncio.sleep(0.05)
        b.submit(queued1)
        b.submit(queued2)
        with pytest.raises(QueueFull):
            b.submit(job(loop, 8, 8, 9.0))
        await b.stop()
    assert running.future.done() and not running.future.exception()
    assert isinstance(queued1.future.exception(), ShuttingDown)
    assert isinstance(queued2.future.exception(), ShuttingDown)


@pytest.mark.anyio
async def test_a_finished_batch_leaves_no_reference_cycle_holding_its_arrays():
    """Jobs must be freed by reference counting when their request is done, not left in a
    job -> batch -> job cycle for the cyclic collector (bench.soak saw RSS double)."""
    import gc
    import weakref

    loop = asyncio.get_running_loop()
    gc.disable()
    try:
        with ThreadPoolExecutor(1) as ex:
            b = MicroBatcher("m", FakeRun(), ex, max_batch=4, max_batch_pixels=10**6, max_wait_ms=0, queue_size=8)
            b.start()
            j = job(loop, 8, 8, 1.0)
            inputs = weakref.ref(j.left)
            b.submit(j)
            await j.future
            await asyncio.sleep(0.05)  # the batch task's done callback runs
            del j
            assert inputs() is None
            await b.stop()
    finally:
        gc.enable()
