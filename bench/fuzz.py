"""Property-based fuzzing of the running service against its own ``openapi.yaml`` with
schemathesis (a client nobody here wrote): a real ``dbstereo serve`` on loopback, a bounded
number of generated requests per operation, and the check that matters most to us: no 5xx.
``make fuzz`` (installs schemathesis into the venv) or ``python -m bench.fuzz [--examples N]``."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from .common import free_port

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--examples", type=int, default=25, help="generated cases per operation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checks", default="not_a_server_error,status_code_conformance,content_type_conformance")
    args = ap.parse_args()
    st = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or shutil.which("schemathesis")
    if st is None:
        print("schemathesis is not installed: make fuzz installs it", file=sys.stderr)
        return 2
    port = free_port()
    env = {**os.environ, "DBSTEREO_HOST": "127.0.0.1", "DBSTEREO_PORT": str(port),
           "DBSTEREO_WARMUP_SHAPES": '["64x96"]', "DBSTEREO_REQUEST_TIMEOUT_MS": "10000"}
    server = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.STDOUT)
    try:
        t_end = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > t_end or server.poll() is not None:
                print("the server did not become ready", file=sys.stderr)
                return 1
            time.sleep(0.3)
        cmd = [st, "run", str(ROOT / "openapi.yaml"), "--url", f"http://127.0.0.1:{port}",
               "--max-examples", str(args.examples), "--seed", str(args.seed), "--checks", args.checks,
               "--request-timeout", "30", "--workers", "1"]
        print(" ".join(cmd), flush=True)
        return subprocess.run(cmd, cwd=ROOT).returncode
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()


if __name__ == "__main__":
    raise SystemExit(main())
