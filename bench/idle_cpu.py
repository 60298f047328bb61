"""CPU time the native stage's threads take while the process sleeps right after a stage call
(numba's OpenMP layer spins idle threads unless OMP_WAIT_POLICY is passive; native.py sets it).
``python -m bench.idle_cpu``: a fresh interpreter per policy, the least CPU of three 150 ms sleeps,
printed for PASSIVE (what the runtime sets) beside ACTIVE (libgomp's spinning)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CODE = """import time, numpy as np, numba
from dbstereo.manifest import Manifest
from dbstereo.runtime.guided_settings import StageSettings
from dbstereo.runtime.guided_stage import GuidedStage
man = Manifest.read("model_store/dbstereo-tiny/model.json")
v = np.random.default_rng(0).random((3, 480, 640), dtype=np.float32)
st = GuidedStage(StageSettings.from_config(man.config))
d = np.full((480, 640), 4.0, np.float32)
st(d, v, v)
cpu = []
for _ in range(3):
    st(d, v, v); c0 = time.process_time(); time.sleep(0.15); cpu.append(time.process_time() - c0)
print(numba.threading_layer(), min(cpu))
"""


def idle_cpu_ms(policy: str) -> tuple[str, float]:
    env = {**os.environ, "OMP_WAIT_POLICY": policy}
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, timeout=600,
                         cwd=ROOT, check=True)
    layer, cpu = out.stdout.split()
    return layer, float(cpu) * 1000


def main() -> None:
    rows = {policy: idle_cpu_ms(policy) for policy in ("PASSIVE", "ACTIVE")}
    for policy, (layer, ms) in rows.items():
        print(f"{policy:8s} threading layer {layer}: {ms:6.1f} ms CPU in a 150 ms sleep after a stage call")
    print(f"ACTIVE / PASSIVE: {rows['ACTIVE'][1] / max(rows['PASSIVE'][1], 0.01):.0f}x")


if __name__ == "__main__":
    main()
