"""Micro-batching, backpressure, deadlines and thread sizing, through the real app."""

from __future__ import annotations

import asyncio
import io

import httpx
import numpy as np
import pytest
from conftest import png_bytes, stereo_pair

from dbstereo.runtime.executor import OnnxStereo
from service.app import create_app
from service.cpu import available_cpus, quota_from_cpu_max


@pytest.fixture
def anyio_backend():
    return "asyncio"


def files_for(left, right):
    return {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}


async def _with_app(settings, fn):
    app = create_app(settings)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test", timeout=60) as client:
            return await fn(app, client)


@pytest.mark.anyio
async def test_concurrent_mixed_shapes_each_get_their_own_answer(settings_factory, model_store):
    shapes = [(64, 96), (64, 96), (96, 128), (64, 96), (96, 128), (70, 90), (64, 96), (96, 128)] * 2
    pairs = [stereo_pair(h, w, shift=2 + i % 5, seed=i) for i, (h, w) in enumerate(shapes)]
    reference = OnnxStereo(model_store / "dbstereo-tiny", intra_threads=2)
    expected = [reference.predict(left, right) for left, right in pairs]

    async def run(app, client):
        async def one(i):
            r = await client.post("/v1/disparity", files=files_for(*pairs[i]), data={"format": "npy"})
            assert r.status_code == 200, r.text
            return i, np.load(io.BytesIO(r.content))
        results = await asyncio.gather(*(one(i) for i in range(len(pairs))))
        return results, app.state.engine.batchers["dbstereo-tiny"].batches_run

    results, batches = await _with_app(settings_factory(max_batch=4, max_batch_pixels=4 * 96 * 128), run)
    for i, disp in results:
        assert disp.shape == shapes[i]
        # The bound (at most 0.1 % of pixels off by over 0.01 px); on the CPU provider each
        # pair of a batch runs alone, so the answer is bit-identical to a single run.
        off = (np.abs(disp - expected[i]) > 0.01).mean()
        assert off <= 0.001, f"request {i}: {off:.2%} of pixels differ from its single run"
    assert batches < len(pairs), "concurrent same-shape requests should have shared batches"


@pytest.mark.anyio
async def test_on_cpu_a_batch_holds_one_pair_unless_max_batch_is_set(settings_factory):
    """The CPU provider runs each pair of a batch alone, so a batch of several only makes its
    pairs wait for each other (and their decodes and encodes bunch up): unset, MAX_BATCH is 1
    there; a value set is kept."""
    async def sizes(app, client):
        return {name: b.max_batch for name, b in app.state.engine.batchers.items()}

    unset = await _with_app(settings_factory(), sizes)
    assert unset and set(unset.values()) == {1}, unset
    assert set((await _with_app(settings_factory(max_batch=3), sizes)).values()) == {3}


def test_answer_does_not_depend_on_batch_mates_or_thread_count(model_store):
    """Straight through the runtime contract: a pair batched with three others, and alone on 1, 2
    and 3 intra-op threads, gets the same disparity (at most 0.1 % of pixels > 0.01 px apart)."""
    from dbstereo.runtime.sessions import batch_splits
    from dbstereo.runtime.views import prepare_views

    pairs = [stereo_pair(96, 128, shift=2 + i, seed=i) for i in range(4)]
    views = [prepare_views(left, right, 32) for left, right in pairs]
    left, right = np.stack([v[0] for v in views]), np.stack([v[1] for v in views])
    runners = {t: OnnxStereo(model_store / "dbstereo-tiny", intra_threads=t) for t in (1, 2, 3)}
    base = runners[2]
    assert batch_splits(base.providers)
    batched = base.run(left, right)[0]
    for i in range(4):
        for t, runner in runners.items():
            alone = runner.run(left[i : i + 1], right[i : i + 1])[0][0]
            assert (np.abs(batched[i] - alone) > 0.01).mean() <= 0.001, (i, t)
    # Without the split, a batch is computed with other rounding (this is what the split is for):
    # still the same pair's answer, a stage's near-tie pixel aside.
    whole = base.run(left, right, split=False)[0]
    assert np.median(np.abs(whole - batched)) < 1e-4
    assert base.network(left[:1], right[:1])[0].shape == (1, 96, 128)


@pytest.mark.anyio
async def test_queue_full_is_503_with_retry_after(settings_factory):
    left, right = stereo_pair(192, 256)

    async def run(app, client):
        rs = await asyncio.gather(*(client.post("/v1/disparity", files=files_for(left, right)) for _ in range(12)))
        metrics = (await client.get("/metrics")).text
        return rs, metrics

    rs, metrics = await _with_app(settings_factory(queue_size=1, max_batch=1), run)
    codes = [r.status_code for r in rs]
    assert set(codes) <= {200, 503} and 503 in codes and 200 in codes, codes
    for r in rs:
        if r.status_code == 503:
            assert r.json()["type"] == "/problems/queue-full"
            assert r.headers["retry-after"] == "1"
    assert 'dbstereo_rejections_total{reason="queue-full"}' in metrics


@pytest.mark.anyio
async def test_expired_request_is_504_and_never_reaches_the_session(settings_factory):
    left, right = stereo_pair(64, 96)

    async def run(app, client):
        batcher = app.state.engine.batchers["dbstereo-tiny"]
        before = batcher.batches_run
        r = await client.post("/v1/disparity", files=files_for(left, right), headers={"X-Request-Timeout-Ms": "0.001"})
        await asyncio.sleep(0.2)  # give the batcher every chance to (wrongly) run it
        after = batcher.batches_run
        ok = await client.post("/v1/disparity", files=files_for(left, right))
        return r, before, after, ok, batcher

    r, before, after, ok, batcher = await _with_app(settings_factory(), run)
    assert r.status_code == 504 and r.json()["type"] == "/problems/deadline-exceeded"
    assert after == before, "an expired request reached the session"
    assert ok.status_code == 200
    assert batcher.depth == 0


@pytest.mark.anyio
async def test_header_can_only_shorten_the_deadline(settings_factory):
    left, right = stereo_pair(64, 96)

    async def run(app, client):
        return await client.post("/v1/disparity", files=files_for(left, right), headers={"X-Request-Timeout-Ms": "600000"})

    r = await _with_app(settings_factory(request_timeout_ms=0.001), run)
    assert r.status_code == 504


def test_thread_count_from_affinity_and_quota():
    assert quota_from_cpu_max("max 100000") is None
    assert quota_from_cpu_max("150000 100000") == 1.5
    assert available_cpus(affinity={0, 1, 2, 3}, quota=None, use_system=False) == 4
    assert available_cpus(affinity={0, 1, 2, 3}, quota=1.5, use_system=False) == 2
    assert available_cpus(affinity={5}, quota=8.0, use_system=False) == 1
    assert available_cpus(affinity={0, 1, 2, 3, 4, 5, 6, 7}, quota=0.2, use_system=False) == 1
    assert available_cpus() >= 1


def test_the_arena_policy_keeps_sizes_that_come_back_and_gives_back_one_off_large_runs():
    from service.arena_policy import ArenaPolicy

    policy = ArenaPolicy(resident_pixels=480 * 640, adopt_after=3, adopt_max_pixels=800 * 1280, window=8)
    assert not policy.shrink_after(480 * 640) and not policy.shrink_after(100)  # resident: kept
    camera = 512 * 768
    assert [policy.shrink_after(camera) for _ in range(4)] == [True, True, False, False]  # adopted the third time
    assert policy.adopted == [camera] and policy.resident_pixels == camera
    assert policy.shrink_after(2000 * 3000) and policy.shrink_after(2000 * 3000)  # one huge request: memory back
    assert policy.shrink_after(2000 * 3000), "a size above adopt_max_pixels is never adopted"
    never = ArenaPolicy(480 * 640, adopt_after=0, adopt_max_pixels=800 * 1280)
    assert all(never.shrink_after(camera) for _ in range(5))
    window = ArenaPolicy(480 * 640, adopt_after=3, adopt_max_pixels=800 * 1280, window=4)
    for size in (camera, 1, 2, 3, camera, 4, 5, 6, camera):  # never 3 times within 4 runs
        window.shrink_after(size + 480 * 640)
    assert window.adopted == []


@pytest.mark.anyio
async def test_rig_sizes_are_warmed_up_and_a_repeated_camera_size_is_adopted(settings_factory, tmp_path):
    import json

    from dbstereo.calibration import StereoCalibration

    k = [[100.0, 0, 48], [0, 100.0, 40], [0, 0, 1]]
    cal = StereoCalibration.from_json({"image_size": [96, 80], "left": {"K": k, "D": [0] * 5},
                                       "right": {"K": k, "D": [0] * 5}, "R": np.eye(3).tolist(), "T": [-0.1, 0, 0]})
    rigs = tmp_path / "rigs"
    rigs.mkdir()
    (rigs / "front.json").write_text(json.dumps(cal.to_json()))
    left, right = stereo_pair(128, 160, shift=4)

    async def run(app, client):
        engine = app.state.engine
        model = engine.models["dbstereo-tiny"]
        warmed = (engine.warmup_sizes(), model.arena.resident_pixels)
        for _ in range(3):
            r = await client.post("/v1/disparity", files=files_for(left, right), data={"format": "npy"})
            assert r.status_code == 200, r.text
        return warmed, list(model.arena.adopted)

    (sizes, resident), adopted = await _with_app(settings_factory(rigs_dir=rigs, warmup_shapes=["64x96"]), run)
    assert sizes == [(64, 96), (80, 96)] and resident == 96 * 96  # the rig's 80 rows pad to 96
    assert adopted == [128 * 160]
