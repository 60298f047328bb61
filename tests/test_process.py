"""Real processes: the image's command line from a non-editable install, and a graceful drain
under concurrent load. These start uvicorn on free loopback ports."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from conftest import ROOT, free_port, png_bytes, stereo_pair, wait_ready


def dockerfile_command() -> tuple[list[str], dict[str, str]]:
    text = (ROOT / "Dockerfile").read_text()
    entry = json.loads(re.search(r"^ENTRYPOINT\s+(\[.*\])", text, re.M).group(1))
    code = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    env = dict(re.findall(r"(DBSTEREO_[A-Z_]+)=(\S+)", code))
    return entry, env


def files():
    left, right = stereo_pair(96, 128)
    return {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}


@pytest.mark.slow
def test_non_editable_install_runs_the_image_command(tmp_path, tiny_export):
    """The Dockerfile's command from a plain (non-editable) install of the package, serving the
    session's network-only export: no native kernel to compile in this venv (the deploy test
    runs the shipped model in the image itself)."""
    _, _, folder = tiny_export
    model_store = tmp_path / "store"
    shutil.copytree(folder, model_store / "dbstereo-test")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    # --no-compile: byte-compiling every dependency is a third of the install and not what this checks.
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-compile", str(ROOT)], check=True, cwd=tmp_path)
    assert subprocess.run([str(py), "-c", "import torch"], capture_output=True).returncode != 0, \
        "the service install must not bring torch"
    where = subprocess.run([str(py), "-c", "import service, dbstereo; print(service.__file__)"], capture_output=True,
                           text=True, cwd=tmp_path, check=True).stdout
    assert str(venv) in where, where
    entry, env = dockerfile_command()
    assert entry[:2] == ["dbstereo", "serve"]
    port = free_port()
    env.update({"DBSTEREO_PORT": str(port), "DBSTEREO_HOST": "127.0.0.1", "DBSTEREO_MODEL_STORE": str(model_store),
                "DBSTEREO_DEFAULT_MODEL": "dbstereo-test", "DBSTEREO_WARMUP_SHAPES": '["64x96"]',
                "PATH": f"{venv / 'bin'}:{os.environ['PATH']}"})
    proc = subprocess.Popen(entry, cwd=tmp_path, env={**os.environ, **env}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        wait_ready(port, proc)
        r = httpx.post(f"http://127.0.0.1:{port}/v1/disparity", files=files(), timeout=30)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        assert httpx.get(f"http://127.0.0.1:{port}/healthz").json() == {"status": "alive"}
        js = httpx.get(f"http://127.0.0.1:{port}/docs/assets/swagger-ui-bundle.js")
        assert js.status_code == 200 and len(js.content) > 100_000, "the base install serves /docs offline"
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=30)
        assert code == 0, proc.stdout.read()


@pytest.mark.slow
def test_graceful_drain_loses_nothing(model_store):
    port = free_port()
    env = {**os.environ, "DBSTEREO_PORT": str(port), "DBSTEREO_HOST": "127.0.0.1",
           "DBSTEREO_MODEL_STORE": str(model_store), "DBSTEREO_WARMUP_SHAPES": '["96x128"]',
           "DBSTEREO_DRAIN_DELAY_S": "1.5", "DBSTEREO_GRACEFUL_TIMEOUT_S": "20", "DBSTEREO_QUEUE_SIZE": "64"}
    dbstereo = Path(sys.executable).parent / "dbstereo"
    proc = subprocess.Popen([str(dbstereo), "serve"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        wait_ready(port, proc)
        results: list[int | str] = []
        lock = threading.Lock()
        payload = files()

        def client(n: int) -> None:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as c:
                for _ in range(n):
                    try:
                        code = c.post("/v1/disparity", files=payload).status_code
                    except httpx.TransportError as e:  # refused after the listener closed: never accepted
                        code = f"refused:{type(e).__name__}"
                    with lock:
                        results.append(code)

        threads = [threading.Thread(target=client, args=(3,)) for _ in range(6)]
        for t in threads:
            t.start()
        time.sleep(0.4)
        proc.send_signal(signal.SIGTERM)
        t_sig = time.monotonic()
        r = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5)
        assert r.status_code == 503 and r.json()["type"] == "/problems/not-ready"
        assert time.monotonic() - t_sig < 1.5, "readiness must turn 503 at once"
        for t in threads:
            t.join(timeout=60)
        assert proc.wait(timeout=30) == 0
        answered = [c for c in results if isinstance(c, int)]
        assert answered and all(c == 200 for c in answered), results
        assert len(answered) >= 6, results
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("var", ["DBSTEREO_MODEL_STORE", "DBSTEREO_HOST", "DBSTEREO_PORT"])
def test_dockerfile_env_is_read_by_settings(var):
    from service.settings import Settings

    _, env = dockerfile_command()
    assert var in env
    field = var.removeprefix("DBSTEREO_").lower()
    assert field in Settings.model_fields
