"""glibc malloc settings for a long-running server that moves large numpy arrays between threads.

Why: every thread that allocates (the codec pool, each model's inference thread, onnxruntime's
and numba's pools) gets its own glibc arena, up to 8 per core, and glibc raises its mmap
threshold each time a large block is freed, so later multi-MB arrays come from those arenas
instead of fresh mappings. Freed, they leave holes the arenas keep: the soak bench saw RSS double
in 30 minutes of steady load. Two arenas and a fixed mmap threshold keep the heap near its
working set.

A fixed mmap threshold also fixes the trim threshold, at glibc's 128 KiB unless set: every
free then hands the top of the heap back to the kernel, and the next pair's arrays (the stage's
1-6 MB planes and views) fault their pages in again, which on a virtual machine is slow: one
run of the runtime took 494-548 ms with those settings against 443-465 ms with a 64 MiB trim
threshold and a 16 MiB mmap threshold (640x480, tiny, the settings switched between runs in one
process). The heap keeps at most TRIM_THRESHOLD_BYTES free at its top, per arena.
A no-op outside glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger("dbstereo.service")

# mallopt parameters (malloc.h).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8
ARENAS = 2
MMAP_THRESHOLD_BYTES = 16 * 1024 * 1024
TRIM_THRESHOLD_BYTES = 64 * 1024 * 1024


def limit_heap_growth(arenas: int = ARENAS, mmap_threshold: int = MMAP_THRESHOLD_BYTES,
                      trim_threshold: int = TRIM_THRESHOLD_BYTES) -> bool:
    """Apply the settings to this process; True where glibc took them."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = (mallopt(M_ARENA_MAX, arenas) == 1 and mallopt(M_MMAP_THRESHOLD, mmap_threshold) == 1
          and mallopt(M_TRIM_THRESHOLD, trim_threshold) == 1)
    if not ok:
        log.warning("glibc mallopt refused the heap settings (arenas %d, mmap threshold %d, trim threshold %d)",
                    arenas, mmap_threshold, trim_threshold)
    return ok
