"""Shared fixtures (a random-init tiny export with spread weights, built once per session; the
shipped model's store) and the order ``make test`` runs in on its two pytest-xdist workers."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def pytest_collection_modifyitems(config, items):
    """Slow tests first, so that the minute-long ones (exports, installs) start while the short
    ones fill the other worker, not at the end; every test of the session export shares one
    xdist worker (``--dist loadgroup``), which builds it once."""
    for item in items:
        if "tiny_export" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("tiny_export"))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory):
    """(checkpoint path, torch model as exported, model directory): a random-init tiny network
    with spread weights, saved as a training checkpoint and exported by the CLI as a user would
    (``dbstereo export --checkpoint C --without-refinement --without-search``).

    The network alone, as the shipped model.onnx is: the full-resolution stages have their own
    graphs and tests (test_pipeline.py, test_native_stage.py). One export serves every test that
    reads a graph written from a checkpoint (an export takes a minute on 2 cores)."""
    import torch

    from dbstereo.cli import main
    from dbstereo.net.export import with_stage_settings, without_refinement
    from dbstereo.net.model import DBStereo
    from dbstereo.net.parity import spread_weights

    torch.manual_seed(0)
    model = spread_weights(DBStereo("tiny")).eval()
    root = tmp_path_factory.mktemp("tiny-export")
    ckpt = root / "checkpoint.pt"
    torch.save({"model": model.state_dict(), "config": model.cfg.to_dict(), "step": 2, "elapsed_s": 1.0}, ckpt)
    out = root / "model"
    assert main(["export", "--checkpoint", str(ckpt), "--output", str(out), "--name", "dbstereo-test",
                 "--version", "0.0.0", "--without-refinement", "--without-search"]) == 0
    exported = with_stage_settings(without_refinement(model), search_radius=0, propagation_steps=()).eval()
    return ckpt, exported, out


def one_phase_runner(folder: Path):
    """The folder's runtime at one phase of the network's grid, no wide-range pass: the function a
    PyTorch model computes in one pass (the runtime's merge of two phases is held by
    tests/test_grid_phases.py)."""
    from dbstereo.runtime.executor import OnnxStereo

    runner = OnnxStereo(folder, intra_threads=2, wide_range=False)
    runner.manifest.network_phases = 1
    return runner


def png_bytes(img) -> bytes:
    """RGB (or gray, RGBA, 16-bit) numpy image -> PNG bytes."""
    import cv2
    import numpy as np

    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., [2, 1, 0, 3]]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    assert ok
    return buf.tobytes()


def stereo_pair(height: int = 96, width: int = 160, shift: int = 6, seed: int = 0):
    """A textured pair of one fronto-parallel surface at disparity ``shift`` px: each left pixel
    (x, y) is the right view's (x - shift, y) (uint8 RGB)."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (height // 4 + 2, (width + shift) // 4 + 2, 3), dtype=np.uint8)
    big = cv2.resize(small, ((width + shift) // 4 * 4 + 8, height + 8), interpolation=cv2.INTER_CUBIC)[:height]
    left = np.ascontiguousarray(big[:, :width])
    right = np.ascontiguousarray(big[:, shift : shift + width])
    return left, right


@pytest.fixture(scope="session")
def model_store(tmp_path_factory):
    """A model store holding the shipped default model if it is there, else the test export."""
    import shutil

    shipped = ROOT / "model_store" / "dbstereo-tiny"
    store = tmp_path_factory.mktemp("store")
    if (shipped / "model.json").exists():
        shutil.copytree(shipped, store / "dbstereo-tiny")
    else:
        raise RuntimeError("model_store/dbstereo-tiny is missing")
    return store


@pytest.fixture(scope="session")
def settings_factory(model_store):
    from service.settings import Settings

    def make(**kw):
        base = {"model_store": model_store, "warmup_shapes": ["64x96"], "intra_op_threads": 2}
        return Settings(**{**base, **kw})

    return make


@pytest.fixture(scope="module")
def client(settings_factory):
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(settings_factory())) as c:
        yield c


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(port: int, proc, timeout: float = 180.0) -> None:
    import time

    import httpx

    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise AssertionError(f"server exited early: {proc.stdout.read() if proc.stdout else ''}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError("server never became ready")


@pytest.fixture(scope="session")
def live_server(model_store):
    """A real `dbstereo serve` (uvicorn) on a loopback port, serving the test store; its URL."""
    import os
    import subprocess
    import sys

    port = free_port()
    env = {**os.environ, "DBSTEREO_MODEL_STORE": str(model_store), "DBSTEREO_HOST": "127.0.0.1",
           "DBSTEREO_PORT": str(port), "DBSTEREO_WARMUP_SHAPES": '["64x96"]', "DBSTEREO_INTRA_OP_THREADS": "2"}
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_ready(port, proc)
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            proc.kill()


def strip_confidence(src: Path, dst: Path) -> Path:
    """A copy of the model folder ``src`` as an export without a confidence output would be: the
    output, the nodes that only fed it and the manifest entry removed (sha256 updated)."""
    import onnx

    from dbstereo.manifest import Manifest, sha256_of

    dst.mkdir(parents=True)
    model = onnx.load(str(src / "model.onnx"))
    keep = [o for o in model.graph.output if o.name != "confidence"]
    del model.graph.output[:]
    model.graph.output.extend(keep)
    producer = {o: n for n in model.graph.node for o in n.output}
    live, todo = set(), [o.name for o in keep]
    while todo:
        n = producer.get(todo.pop())
        if n is not None and id(n) not in live:
            live.add(id(n))
            todo.extend(n.input)
    nodes = [n for n in model.graph.node if id(n) in live]
    assert len(nodes) < len(model.graph.node), "the source had no confidence output to strip"
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    onnx.save(model, str(dst / "model.onnx"))
    man = Manifest.read(src / "model.json")
    man.confidence_output = None
    man.network_phases = 1  # two phases are merged by their confidence (runtime/grid_phases.py)
    man.stage_graph = man.pipeline = man.profiles = None  # as exported before any existed: model.onnx alone
    man.sha256 = sha256_of(dst / "model.onnx")
    man.write(dst / "model.json")
    return dst


@pytest.fixture
def server(model_store):
    """Start ``dbstereo serve`` with short timeouts; yields (port, process)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    procs = []

    def start(**env_extra):
        port = int(env_extra.get("DBSTEREO_PORT") or free_port())  # a given port: a restart on the same one
        env = {**os.environ, "DBSTEREO_PORT": str(port), "DBSTEREO_HOST": "127.0.0.1",
               "DBSTEREO_MODEL_STORE": str(model_store), "DBSTEREO_WARMUP_SHAPES": '["64x96"]',
               "DBSTEREO_HEADER_TIMEOUT_S": "1", "DBSTEREO_BODY_TIMEOUT_S": "2", "DBSTEREO_MAX_CONNECTIONS": "8",
               **env_extra}
        proc = subprocess.Popen([str(Path(sys.executable).parent / "dbstereo"), "serve"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.append(proc)
        wait_ready(port, proc)
        return port, proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
