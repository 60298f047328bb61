"""The deployment test (`make deploy-test`): the real image, two replicas from deploy/compose.yaml
and nginx with deploy/nginx.conf, all on loopback, under load through a rolling restart and a hard
kill. Fails if the rolling restart (or steady load) loses a request.

Steps: start a Docker engine if none answers; use python:3.11-slim if it can be had, else build a
Debian base (deploy/base-image.sh, cached); build the image; check it (size, user, no pip); start the
replicas with docker compose and nginx from Debian's package; drive bounded load from N client
threads while each phase runs; count per phase (sent, 200, 503, lost); tear everything down.
A request counts as lost when it got no HTTP answer or one other than 200 and 503 (503 carries
Retry-After: the client was told to come back; nothing was dropped silently). Beside the load, one
``StereoClient.stream`` session through nginx runs from the steady phase to the end of the
rolling restart: every frame it sends must come back answered, in order (a drained replica closes
the session with 1012 and the client reopens it on the other).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
PROJECT = "dbstereo-deploytest"
REPLICAS = {"replica-1": 8001, "replica-2": 8002}
LB = "http://127.0.0.1:8080"
SLIM = "python:3.11-slim"
DEBIAN_BASE = "dbstereo-base:bookworm"
# After a restarted replica is ready, nginx still counts it out until its fail_timeout (3 s in
# deploy/nginx.conf) has passed and a request has found it back: wait this long before the next.
LB_READMIT_S = 4.0


def sh(*cmd: str, check: bool = True, timeout: float = 900, env: dict | None = None, quiet: bool = False
       ) -> subprocess.CompletedProcess:
    if not quiet:
        print("+", " ".join(cmd), flush=True)
    return subprocess.run(cmd, check=check, timeout=timeout, text=True, capture_output=True,
                          env={**os.environ, **(env or {})})


def ensure_engine(log_dir: Path) -> subprocess.Popen | None:
    """A running Docker engine: the one there is, or one started here (root; no bridge, no iptables:
    every container in this test uses host networking on loopback)."""
    if sh("docker", "info", check=False, quiet=True).returncode == 0:
        return None
    dockerd = shutil.which("dockerd")
    if dockerd is None:
        sys.exit("no Docker engine answers and dockerd is not installed (apt-get install docker.io)")
    log = open(log_dir / "dockerd.log", "w")  # noqa: SIM115 - lives as long as the engine
    proc = subprocess.Popen([dockerd, "--bridge=none", "--iptables=false"], stdout=log, stderr=log)
    for _ in range(60):
        if sh("docker", "info", check=False, quiet=True).returncode == 0:
            return proc
        time.sleep(1)
    sys.exit("dockerd did not come up in 60 s; see " + str(log_dir / "dockerd.log"))


def choose_base() -> str:
    """python:3.11-slim where a registry serves it; otherwise a Debian base made from packages."""
    if sh("docker", "image", "inspect", SLIM, check=False, quiet=True).returncode == 0:
        return SLIM
    if sh("docker", "pull", SLIM, check=False, timeout=60).returncode == 0:
        return SLIM
    print(f"{SLIM} cannot be pulled here: building {DEBIAN_BASE} from Debian's packages", flush=True)
    out = sh("bash", str(DEPLOY / "base-image.sh"), DEBIAN_BASE, timeout=900)
    print(out.stdout[-400:], flush=True)
    return DEBIAN_BASE


def build_image(base: str, tag: str) -> dict:
    t0 = time.monotonic()
    sh("docker", "build", "--network", "host", "--build-arg", f"BASE_IMAGE={base}", "-t", tag, str(ROOT))
    size = int(sh("docker", "image", "inspect", tag, "--format", "{{.Size}}", quiet=True).stdout.strip())
    user = sh("docker", "run", "--rm", "--network", "none", "--entrypoint", "id", tag, "-u", quiet=True).stdout.strip()
    pip = sh("docker", "run", "--rm", "--network", "none", "--entrypoint", "python", tag, "-c", "import pip",
             check=False, quiet=True).returncode
    torch = sh("docker", "run", "--rm", "--network", "none", "--entrypoint", "python", tag, "-c", "import torch",
               check=False, quiet=True).returncode
    info = {"base": base, "build_s": round(time.monotonic() - t0, 1), "size_mb": round(size / 1e6, 1), "uid": user,
            "pip_importable": pip == 0, "torch_importable": torch == 0}
    print("image:", info, flush=True)
    return info


def compose(*args: str, image: str, base: str) -> subprocess.CompletedProcess:
    exe = ["docker-compose"] if shutil.which("docker-compose") else ["docker", "compose"]
    return sh(*exe, "-p", PROJECT, "-f", str(DEPLOY / "compose.yaml"), *args,
              env={"DBSTEREO_IMAGE": image, "BASE_IMAGE": base}, timeout=300)


def container(service: str) -> str:
    ids = sh("docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={PROJECT}",
             "--filter", f"label=com.docker.compose.service={service}", quiet=True).stdout.split()
    if len(ids) != 1:
        raise RuntimeError(f"expected one container for {service}, found {ids}")
    return ids[0]


def wait_ready(port: int, timeout: float = 300) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                return time.monotonic() - t0
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    # Say why: the replica's own log (less the probes), where a model that failed to load says so.
    name = next(n for n, p in REPLICAS.items() if p == port)
    try:
        logs = sh("docker", "logs", "--tail", "400", container(name), quiet=True)
        lines = [ln for ln in (logs.stdout + logs.stderr).splitlines() if "/readyz" not in ln and "/healthz" not in ln]
        print(f"--- {name} log (probes left out) ---", *lines[-40:], sep="\n", file=sys.stderr)
    except Exception as exc:  # noqa: BLE001 - the timeout below is the error; the log is a courtesy
        print(f"(no log from {name}: {exc})", file=sys.stderr)
    raise RuntimeError(f"replica on :{port} not ready after {timeout} s")


def start_nginx(prefix: Path, log_path: Path) -> subprocess.Popen:
    nginx = shutil.which("nginx") or "/usr/sbin/nginx"
    if not Path(nginx).exists():
        sys.exit("nginx is not installed (apt-get install nginx-light)")
    log = open(log_path, "w")  # noqa: SIM115
    proc = subprocess.Popen([nginx, "-g", "daemon off;", "-p", str(prefix), "-c", str(DEPLOY / "nginx.conf")],
                            stdout=log, stderr=log)
    for _ in range(40):
        try:
            httpx.get(LB + "/healthz", timeout=2)
            return proc
        except httpx.HTTPError:
            time.sleep(0.25)
    raise RuntimeError("nginx did not answer on 127.0.0.1:8080")


class Load:
    """N client threads posting the sample pair through nginx until stopped; each answer is counted
    under the phase that was current when its request was sent (``settle`` waits until a phase's
    requests have all been answered)."""

    def __init__(self, clients: int, pair: tuple[bytes, bytes]) -> None:
        self.phase = "warm"
        self.counts: dict[str, Counter] = {}
        self.errors: dict[str, Counter] = {}
        self._in_flight: Counter = Counter()
        self._lock = threading.Condition()
        self._stop = threading.Event()
        self._pair = pair
        self._threads = [threading.Thread(target=self._run, daemon=True) for _ in range(clients)]

    def _record(self, phase: str, outcome: str, error: str = "") -> None:
        with self._lock:
            self.counts.setdefault(phase, Counter())[outcome] += 1
            self.counts[phase]["sent"] += 1
            if error:
                self.errors.setdefault(phase, Counter())[error] += 1
            self._in_flight[phase] -= 1
            self._lock.notify_all()

    def settle(self, phase: str, timeout: float = 60.0) -> None:
        """Wait until every request sent during ``phase`` has its answer: with inference at
        seconds per request, a request sent near a phase's end may still be queued when the next
        phase starts, and a hard kill then must not be charged to the phase before it."""
        with self._lock:
            self._lock.wait_for(lambda: self._in_flight[phase] == 0, timeout=timeout)

    def _run(self) -> None:
        left, right = self._pair
        with httpx.Client(timeout=40) as client:
            while not self._stop.is_set():
                with self._lock:
                    phase = self.phase
                    self._in_flight[phase] += 1
                try:
                    r = client.post(LB + "/v1/disparity", files={"left": ("l.png", left, "image/png"),
                                                                 "right": ("r.png", right, "image/png")},
                                    data={"format": "npy"})
                    if r.status_code == 200:
                        self._record(phase, "200")
                    elif r.status_code == 503:
                        self._record(phase, "503")
                        time.sleep(float(r.headers.get("retry-after", "1")))
                    else:
                        self._record(phase, "lost", f"HTTP {r.status_code}: {r.text[:120]}")
                except httpx.HTTPError as e:
                    self._record(phase, "lost", f"{type(e).__name__}: {e}"[:160])

    def __enter__(self) -> Load:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=60)

    def table(self) -> dict:
        return {p: {k: c.get(k, 0) for k in ("sent", "200", "503", "lost")} | (
            {"errors": dict(self.errors[p])} if p in self.errors else {}) for p, c in self.counts.items()}


class StreamLoad:
    """One /v1/stream session through nginx, a frame every ``period_s``, until stopped: frames
    sent, answered, dropped, and the error that ended it, if any."""

    def __init__(self, pair: tuple[bytes, bytes], period_s: float = 0.1) -> None:
        import cv2
        import numpy as np

        decoded = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in pair]
        if any(d is None for d in decoded):
            raise ValueError("the sample pair does not decode")
        self.views = [np.ascontiguousarray(d[..., ::-1]) for d in decoded if d is not None]
        self.period_s = period_s
        self.sent = self.answered = self.dropped = 0
        self.error = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _frames(self):
        while not self._stop.is_set():
            self.sent += 1
            yield self.views[0], self.views[1]
            time.sleep(self.period_s)

    def _run(self) -> None:
        from dbstereo.client import StereoClient

        try:
            with StereoClient(LB, retries=30, timeout=40) as client:
                for disp, _ in client.stream(self._frames(), in_flight=2):
                    if disp is None:
                        self.dropped += 1
                    else:
                        self.answered += 1
        except Exception as e:  # noqa: BLE001 - recorded, and the test fails on it
            self.error = f"{type(e).__name__}: {e}"[:300]

    def start(self) -> StreamLoad:
        self._thread.start()
        return self

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join(timeout=120)
        return {"sent": self.sent, "answered": self.answered, "dropped": self.dropped, "error": self.error,
                "finished": not self._thread.is_alive()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--steady-s", type=float, default=10.0)
    ap.add_argument("--after-kill-s", type=float, default=5.0)
    ap.add_argument("--tag", default="dbstereo-service:deploytest")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "deploy" / "deploy-test.json")
    ap.add_argument("--record", action="store_true", help="also write bench/results/deploy.json (README source)")
    args = ap.parse_args(argv)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    engine = ensure_engine(args.out.parent)
    base = choose_base()
    image = build_image(base, args.tag)
    failures: list[str] = []
    if image["pip_importable"] or image["torch_importable"]:
        failures.append(f"the image has pip or torch: {image}")
    if image["uid"] != "10001":
        failures.append(f"the image runs as uid {image['uid']}, not 10001")

    pair = tuple((ROOT / "service" / "static" / f"sample-{s}.png").read_bytes() for s in ("left", "right"))
    prefix = Path(tempfile.mkdtemp(prefix="dbstereo-nginx-"))
    nginx = None
    compose("down", "-t", "5", image=args.tag, base=base)
    result: dict = {"image": image, "clients": args.clients}
    try:
        compose("up", "-d", "--no-build", *REPLICAS, image=args.tag, base=base)
        result["ready_s"] = {name: round(wait_ready(port), 1) for name, port in REPLICAS.items()}
        nginx = start_nginx(prefix, args.out.parent / "nginx.log")
        restarts = []
        with Load(args.clients, pair) as load:  # type: ignore[arg-type]
            time.sleep(2)
            load.phase = "steady"
            stream = StreamLoad(pair).start()  # type: ignore[arg-type]
            time.sleep(args.steady_s)
            load.phase = "rolling-restart"
            for name, port in REPLICAS.items():
                cid = container(name)
                t0 = time.monotonic()
                sh("docker", "stop", "-t", "40", cid, timeout=60)
                stop_s = time.monotonic() - t0
                code = sh("docker", "inspect", cid, "--format", "{{.State.ExitCode}}", quiet=True).stdout.strip()
                sh("docker", "start", cid)
                restarts.append({"replica": name, "stop_s": round(stop_s, 1), "exit_code": int(code),
                                 "ready_s": round(wait_ready(port), 1)})
                time.sleep(LB_READMIT_S)
            result["stream"] = stream.stop()
            load.phase = "hard-kill"
            load.settle("rolling-restart")
            cid = container("replica-1")
            sh("docker", "kill", cid)
            time.sleep(args.after_kill_s)
            sh("docker", "start", cid)
            wait_ready(REPLICAS["replica-1"])
            time.sleep(LB_READMIT_S)
            load.phase = "after"
            time.sleep(2)
        result["restarts"] = restarts
        result["phases"] = load.table()
    finally:
        if nginx is not None:
            nginx.terminate()
            nginx.wait(timeout=10)
        compose("down", "-t", "40", image=args.tag, base=base)
        shutil.rmtree(prefix, ignore_errors=True)
        if engine is not None:
            engine.terminate()

    phases = result["phases"]
    for name in ("steady", "rolling-restart"):
        p = phases.get(name, {})
        if not p.get("200"):
            failures.append(f"{name}: no request succeeded")
        if p.get("lost"):
            failures.append(f"{name}: {p['lost']} requests lost: {p.get('errors')}")
    st = result.get("stream", {})
    if st.get("error") or not st.get("finished") or st.get("dropped") or st.get("answered", 0) != st.get("sent", -1) \
            or not st.get("answered"):
        failures.append(f"the stream through the rolling restart lost frames or failed: {st}")
    for r in result["restarts"]:
        if r["exit_code"] != 0:
            failures.append(f"{r['replica']} exited {r['exit_code']} on docker stop")
    result["failures"] = failures
    text = json.dumps(result, indent=1)
    print(text)
    args.out.write_text(text + "\n")
    if args.record:
        (ROOT / "bench" / "results" / "deploy.json").write_text(text + "\n")
    if failures:
        print("DEPLOY TEST FAILED:", *failures, sep="\n  ", file=sys.stderr)
        return 1
    print("deploy test passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
