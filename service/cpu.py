"""How many CPUs this process may really use: affinity and cgroup quota, not the host's count
(onnxruntime sees the host's cores inside a container and oversubscribes)."""

from __future__ import annotations

import math
import os
from pathlib import Path


def quota_from_cpu_max(text: str) -> float | None:
    """cgroup v2 ``cpu.max``: "max 100000" (no limit) or "150000 100000" (1.5 CPUs)."""
    parts = text.split()
    if len(parts) != 2 or parts[0] == "max":
        return None
    return int(parts[0]) / int(parts[1])


def read_cgroup_quota(root: Path = Path("/sys/fs/cgroup")) -> float | None:
    try:
        return quota_from_cpu_max((root / "cpu.max").read_text())
    except (OSError, ValueError):
        pass
    try:  # cgroup v1
        q = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        p = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return q / p if q > 0 and p > 0 else None
    except (OSError, ValueError):
        return None


def available_cpus(affinity: set[int] | None = None, quota: float | None = None, use_system: bool = True) -> int:
    """min(affinity size, ceil(quota)), at least 1."""
    if affinity is None and use_system:
        affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    if quota is None and use_system:
        quota = read_cgroup_quota()
    n = len(affinity) if affinity else (os.cpu_count() or 1)
    if quota is not None:
        n = min(n, max(1, math.ceil(quota)))
    return max(1, n)
