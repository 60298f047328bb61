"""``/v1/stream`` (service/streams.py) through the real app and the real runtime: the first frame
is the single request's answer, frames arrive as images or raw arrays, a bad frame is answered
with an error and the session goes on, the latest frame wins, limits and drain close with their
codes; the temporal prior (dbstereo/runtime/temporal.py) steadies a jittered, noisy static
sequence and does not lag the generator's moving one; StereoClient.stream on a live server,
through a restart."""

from __future__ import annotations

import io
import json
import struct
import threading

import numpy as np
import pytest
from conftest import png_bytes, stereo_pair
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from dbstereo.runtime.executor import OnnxStereo
from dbstereo.runtime.temporal import TemporalPrior
from service.app import create_app
from service.streams import pack


@pytest.fixture(scope="module")
def pair():
    return stereo_pair(96, 160, shift=6, seed=3)


@pytest.fixture(scope="module")
def app_client(settings_factory):
    with TestClient(create_app(settings_factory())) as c:
        yield c


def frame(frame_id, left, right, raw=False) -> bytes:
    if raw:
        return pack({"id": frame_id, "left": left.nbytes, "right": right.nbytes, "shape": list(left.shape)},
                    left.tobytes(), right.tobytes())
    a, b = png_bytes(left), png_bytes(right)
    return pack({"id": frame_id, "left": len(a), "right": len(b)}, a, b)


def answer(message: bytes):
    (n,) = struct.unpack(">I", message[:4])
    header = json.loads(message[4 : 4 + n])
    at = 4 + n
    disp = np.load(io.BytesIO(message[at : at + header["disparity"]]))
    conf = None
    if "confidence" in header:
        conf = np.load(io.BytesIO(message[at + header["disparity"] : at + header["disparity"] + header["confidence"]]))
    return header, disp, conf


def single(client, left, right) -> np.ndarray:
    r = client.post("/v1/disparity", files={"left": ("l.png", png_bytes(left)), "right": ("r.png", png_bytes(right))},
                    data={"format": "npy"})
    assert r.status_code == 200, r.text
    return np.load(io.BytesIO(r.content))


def test_the_first_frame_is_the_single_requests_answer_as_image_or_raw_array(app_client, pair):
    want = single(app_client, *pair)
    with app_client.websocket_connect("/v1/stream") as ws:
        ws.send_text(json.dumps({"confidence": True}))
        ready = ws.receive_json()
        assert ready["type"] == "ready" and ready["model"] == "dbstereo-tiny" and ready["quality"] == "balanced"
        ws.send_bytes(frame(7, *pair))
        header, disp, conf = answer(ws.receive_bytes())
        assert header["id"] == 7 and header["model"] == "dbstereo-tiny" and header["version"] == ready["version"]
        assert {"decode", "queue", "infer", "encode", "total"} <= set(header["timings"])
        assert (np.abs(disp - want) <= 0.01).mean() >= 0.995
        assert conf is not None and conf.shape == disp.shape and 0 <= conf.min() and conf.max() <= 1
        ws.send_bytes(frame("raw", *pair, raw=True))
        header, raw_disp, _ = answer(ws.receive_bytes())
        assert header["id"] == "raw" and header["prior"]["reset"] is False
        # The same pair again: static, so the prior holds the first answer where the new one differs.
        assert np.abs(raw_disp - disp).max() <= 0.5 + 1e-5


def test_a_bad_frame_gets_an_error_and_the_session_goes_on(app_client, pair):
    left, right = pair
    with app_client.websocket_connect("/v1/stream") as ws:
        ws.send_text("{}")
        assert ws.receive_json()["type"] == "ready"
        bad = [b"junk", pack({"id": 1, "left": 3, "right": 3}, b"abc", b"def"),
               pack({"id": 2, "left": 5, "right": 99}, b"x" * 6),
               pack({"id": 3, "left": 12, "right": 12, "shape": [2, 2, 3]}, b"x" * 12, b"y" * 12),
               pack({"id": 4, "left": 4, "right": 4, "shape": [9000, 9000]}, b"x" * 4, b"y" * 4),
               frame(5, left, right[:, :-8])]
        types = []
        for message in bad:
            ws.send_bytes(message)
            note = ws.receive_json()
            assert note["type"] == "error"
            types.append(note["problem"]["type"])
        ws.send_text("a text frame")
        assert ws.receive_json()["problem"]["type"] == "/problems/invalid-frame"
        assert types == ["/problems/invalid-frame", "/problems/unsupported-media-type", "/problems/invalid-frame",
                         "/problems/image-too-small", "/problems/image-too-large", "/problems/shape-mismatch"]
        ws.send_bytes(frame(6, left, right))
        header, disp, _ = answer(ws.receive_bytes())
        assert header["id"] == 6 and np.isfinite(disp).all()


def test_a_bad_opening_is_refused_with_1008(app_client):
    for opening, slug in (("not json", "invalid-frame"), (json.dumps({"quality": "turbo"}), "invalid-parameter"),
                          (json.dumps({"model": "nope"}), "unknown-model"), (json.dumps({"colour": 1}),
                                                                              "invalid-parameter"),
                          (json.dumps({"rig": "nope"}), "unknown-rig")):
        with app_client.websocket_connect("/v1/stream") as ws:
            ws.send_text(opening)
            note = ws.receive_json()
            assert note["type"] == "error" and note["problem"]["type"] == f"/problems/{slug}", opening
            with pytest.raises(WebSocketDisconnect) as e:
                ws.receive_text()
            assert e.value.code == 1008 and e.value.reason == slug


def test_the_latest_frame_wins_and_the_answer_says_which_were_dropped(app_client):
    left, right = stereo_pair(192, 320, shift=6, seed=4)
    with app_client.websocket_connect("/v1/stream") as ws:
        ws.send_text(json.dumps({"max_pending": 1}))
        assert ws.receive_json()["type"] == "ready"
        for i in range(5):  # back to back: each one arrives while the first runs
            ws.send_bytes(frame(i, left, right, raw=True))
        answered, dropped, noted = [], [], []
        while len(answered) + len(noted) < 5:
            message = ws.receive()
            if message.get("text"):
                note = json.loads(message["text"])
                assert note["type"] == "dropped"
                noted.append(note["id"])
            else:
                header, _, _ = answer(message["bytes"])
                answered.append(header["id"])
                dropped += header["dropped"]
        assert answered[0] == 0 and answered[-1] == 4 and answered == sorted(answered)
        assert sorted(answered + noted) == list(range(5)) and noted, (answered, noted)
        assert sorted(dropped) == sorted(noted)
    metrics = app_client.get("/metrics").text
    assert 'dbstereo_stream_frames_total{outcome="dropped"}' in metrics


def test_limits_close_with_their_codes(settings_factory, pair):
    with TestClient(create_app(settings_factory(max_streams=1, stream_idle_s=0.5))) as c:
        with c.websocket_connect("/v1/stream") as first:
            first.send_text("{}")
            assert first.receive_json()["type"] == "ready"
            with pytest.raises(WebSocketDenialResponse) as denied:
                with c.websocket_connect("/v1/stream"):
                    pass
            assert denied.value.status_code == 503 and denied.value.headers["retry-after"] == "1"
            assert denied.value.json()["type"] == "/problems/queue-full"
            with pytest.raises(WebSocketDisconnect) as e:  # no frame for 0.5 s
                first.receive_text()
            assert e.value.code == 1000 and "idle" in e.value.reason
        assert "dbstereo_stream_sessions 0.0" in c.get("/metrics").text


def test_on_drain_the_frames_received_are_answered_then_the_stream_closes_with_1012(settings_factory, pair):
    app = create_app(settings_factory())
    with TestClient(app) as c, c.websocket_connect("/v1/stream") as ws:
        ws.send_text("{}")
        assert ws.receive_json()["type"] == "ready"
        ws.send_bytes(frame(1, *pair))
        ws.send_bytes(frame(2, *pair))
        header, _, _ = answer(ws.receive_bytes())
        app.state.engine.start_draining()
        ids = [header["id"]]
        with pytest.raises(WebSocketDisconnect) as e:
            while True:
                ids.append(answer(ws.receive_bytes())[0]["id"])
        assert e.value.code == 1012 and ids == [1, 2]
        with pytest.raises(WebSocketDenialResponse) as denied:  # a new stream goes to another replica
            with c.websocket_connect("/v1/stream"):
                pass
        assert denied.value.status_code == 503 and denied.value.json()["type"] == "/problems/not-ready"
        app.state.engine.draining = False


def test_the_prior_steadies_a_jittered_noisy_static_sequence_and_keeps_up_with_motion():
    """On the runtime directly (what a session applies to each answer): Aloe's or the
    generator's static pair with whole-pixel jitter and fresh sigma-2 noise moves far less with
    the prior; on a moving generated sequence no frame's bad-2 is 0.5 points worse."""
    from dbstereo.data.sequence import moving_sequence
    from dbstereo.metrics import stereo_metrics
    from dbstereo.stability import noisy, sequence_flicker

    runtime = OnnxStereo("model_store/dbstereo-tiny", intra_threads=2)
    seq = moving_sequence(1, frames=5)
    left, right = seq[0]["left"], seq[0]["right"]
    shares = []
    for use in (False, True):
        prior = TemporalPrior()

        def predict(a, b, prior=prior, use=use):
            d, c = runtime.predict_all(a, b)
            return (prior.update(a, d, c)[0] if use else d), c

        counts = sequence_flicker(predict, left, right, 192, 2.0, seed=0)
        shares.append(counts["model_textured"][0] / counts["model_textured"][1])
    assert shares[1] < 0.25 * shares[0], shares
    prior = TemporalPrior()
    for t, f in enumerate(seq):
        rng = np.random.default_rng([1, t])
        a, b = noisy(f["left"], 2.0, rng), noisy(f["right"], 2.0, rng)
        d, c = runtime.predict_all(a, b)
        held, _ = prior.update(a, d, c)
        assert stereo_metrics(held, f["disparity"], 192)["bad2"] <= stereo_metrics(d, f["disparity"], 192)["bad2"] + 0.5


def test_prior_follows_an_approaching_surface_and_steps_aside_where_the_network_is_lost():
    """The generator's sequence 6 has a surface approaching by about 2 px a frame that the slew
    alone lags (+1.44 points of bad-2 at frame 2 without the trend release); sequence 3's fine
    stripe wall loses the network (+5.52 points at frame 6 when an earlier guess is held)."""
    from dbstereo.data.sequence import moving_sequence
    from dbstereo.metrics import stereo_metrics
    from dbstereo.runtime.temporal import PriorSettings
    from dbstereo.stability import noisy_moving

    runtime = OnnxStereo("model_store/dbstereo-tiny", intra_threads=2)
    for seed, frames in ((6, 4), (3, 8)):
        seq = moving_sequence(seed, frames=frames)
        answers = [(a, *runtime.predict_all(a, b), f["disparity"])
                   for (a, b), f in zip(noisy_moving(seq, seed), seq, strict=True)]

        def worst(settings: PriorSettings | None, answers=answers) -> tuple[float, list[bool]]:
            prior, diffs, resets = TemporalPrior(settings), [], []
            for a, d, c, gt in answers:
                held, step = prior.update(a, d, c)
                resets.append(step.reset)
                diffs.append(stereo_metrics(held, gt, 192)["bad2"] - stereo_metrics(d, gt, 192)["bad2"])
            return max(diffs), resets

        got, resets = worst(None)
        assert got <= 0.5, (seed, got)
        if seed == 6:
            assert worst(PriorSettings(trend_px=0.0))[0] > 0.5  # the trend release is what follows it
        else:
            assert all(resets)  # lost on every frame: the new answer stands


def test_the_stream_knows_the_network_is_lost_on_frames_that_skip_the_wide_range_pass(app_client):
    """Sequence 3's stripe wall through /v1/stream: nothing near, so most frames skip the
    wide-range pass, whose confidence (two scales that disagree) is what shows the network lost;
    the prior keeps that judgement, lets every answer stand and stays within 0.5 points of the
    single requests."""
    from dbstereo.data.sequence import moving_sequence
    from dbstereo.metrics import stereo_metrics
    from dbstereo.stability import noisy_moving

    seq = moving_sequence(3, frames=6)
    views = noisy_moving(seq, 3)
    with app_client.websocket_connect("/v1/stream") as ws:
        ws.send_text(json.dumps({"format": "npy"}))
        assert ws.receive_json()["type"] == "ready"
        got = []
        for t, (a, b) in enumerate(views):
            ws.send_bytes(frame(t, a, b, raw=True))
            got.append(answer(ws.receive_bytes())[:2])
    assert sum(not h["wide_range"] for h, _ in got) >= 2  # the case: frames without the pass
    assert all(h["prior"]["reset"] for h, _ in got[1:])
    for (_, disp), (a, b), f in zip(got, views, seq, strict=True):
        alone = single(app_client, a, b)
        assert stereo_metrics(disp, f["disparity"], 192)["bad2"] <= stereo_metrics(alone, f["disparity"], 192)["bad2"] + 0.5


def test_stereo_client_stream_on_a_live_server(live_server, pair):
    from dbstereo.client import StereoClient

    left, right = pair
    with StereoClient(live_server) as c:
        want, _ = c.disparity_and_confidence(left, right)
        frames = [(left, right)] * 4 + [(np.ascontiguousarray(left[..., 0]), np.ascontiguousarray(right[..., 0]))]
        out = list(c.stream(frames))
        fast = list(c.stream([(left, right)], quality="fast", prior=False))
    assert len(out) == 5 and all(d is not None and d.dtype == np.float32 and d.shape == left.shape[:2] for d, _ in out)
    assert (np.abs(out[0][0] - want) <= 0.01).mean() >= 0.995
    assert all(conf is not None for _, conf in out)
    assert np.abs(fast[0][0] - want).max() > 0.01  # the session's quality ran


@pytest.mark.slow
def test_stereo_client_stream_survives_a_restart_of_the_service(server, pair):
    """The service drains (SIGTERM) mid-stream and comes back on the same port: every frame is
    answered once, in order; none is lost."""
    import signal

    from dbstereo.client import StereoClient

    port, proc = server()
    left, right = pair
    sent = threading.Event()

    def frames():
        for i in range(8):
            if i == 3:
                sent.set()
            yield left, right

    out: list = []

    def consume():
        with StereoClient(f"http://127.0.0.1:{port}", retries=20) as c:
            out.extend(c.stream(frames(), in_flight=2))

    t = threading.Thread(target=consume)
    t.start()
    assert sent.wait(60)
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)
    server(DBSTEREO_PORT=str(port))
    t.join(120)
    assert not t.is_alive()
    assert len(out) == 8 and all(d is not None for d, _ in out)


def test_a_client_waiting_for_its_answers_is_not_idle(settings_factory):
    """The idle close counts only while no frame waits or runs: a frame that takes longer than
    the idle limit is answered, and the session closes as idle after that."""
    left, right = stereo_pair(384, 640, shift=6, seed=5)
    with TestClient(create_app(settings_factory(stream_idle_s=0.05))) as c, c.websocket_connect("/v1/stream") as ws:
        ws.send_text("{}")
        assert ws.receive_json()["type"] == "ready"
        ws.send_bytes(frame(1, left, right, raw=True))
        header, _, _ = answer(ws.receive_bytes())
        assert header["id"] == 1 and header["timings"]["total"] > 50
        with pytest.raises(WebSocketDisconnect) as e:
            ws.receive_text()
        assert e.value.code == 1000 and "idle" in e.value.reason
