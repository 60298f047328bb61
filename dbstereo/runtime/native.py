"""numba, set up once for every native kernel of the runtime (the guided stage, the context
upsampler): its cache directory, its threads' idle policy, its thread count, and the lock its
parallel kernels run under."""

from __future__ import annotations

import logging
import os
import stat
import tempfile
import threading

_CACHE: str | None = None
log = logging.getLogger("dbstereo.runtime")


def private_dir(path: str) -> str:
    """``path`` if it is a directory this user owns that nobody else can write (made so if it
    does not exist), else a fresh private one from ``tempfile.mkdtemp``. Why: numba unpickles the
    index files of its cache; under a shared /tmp, another user who made the predictable
    directory first could plant a pickle that runs as the service, or make warm-up fail for good."""
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
        if stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid() and not st.st_mode & 0o022:
            return path
        why = ("a symlink" if stat.S_ISLNK(st.st_mode) else "not a directory" if not stat.S_ISDIR(st.st_mode)
               else f"owned by uid {st.st_uid}" if st.st_uid != os.geteuid() else "writable by others")
    except OSError as e:
        why = str(e)
    fresh = tempfile.mkdtemp(prefix="dbstereo-numba-")
    log.warning("kernel cache %s is %s: using %s instead (kernels compile again)", path, why, fresh)
    return fresh


def numba_module():
    """numba, its kernel cache pointed at NUMBA_CACHE_DIR (default $TMPDIR/dbstereo-numba), a
    private directory (``private_dir``).

    The cache directory must be set here, not only in the environment: numba reads the variable
    once, when it is first imported, and whoever imported it first (a probe, a test) would leave
    it unset. Unset, numba caches next to the source or under $HOME, and in the read-only
    container neither is writable: every kernel then fails to compile ("no locator available").
    """
    global _CACHE
    if _CACHE is None:
        asked = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(os.environ.get("TMPDIR", "/tmp"), "dbstereo-numba")
        _CACHE = os.environ["NUMBA_CACHE_DIR"] = private_dir(asked)
    cache = _CACHE
    # numba's OpenMP threading layer (libgomp) spins its idle threads after every parallel
    # kernel; right after the stage comes the next network run (or a codec), and the spinning
    # threads took its cores: one pass (network + stage) 44 ms longer than the two timed apart
    # (640x480, 2 threads, AMD EPYC), no gap with passive waiting. libgomp reads this when it
    # starts, at numba's first parallel kernel; a value set by the user wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import numba

    if numba.config.CACHE_DIR != cache:
        numba.config.CACHE_DIR = cache
    return numba


def available() -> bool:
    """Whether numba is installed (the native kernels can run)."""
    try:
        numba_module()
    except ImportError:
        return False
    return True


# numba's default threading layer (workqueue) must not run parallel kernels from two threads at
# once (it aborts the process): the service's models each have their own inference thread.
RUN_LOCK = threading.Lock()


def set_threads(n: int) -> None:
    """The native kernels' threads (numba's pool): the runtime's intra-op count, 0 = numba's default."""
    nb = numba_module()
    if n > 0:
        nb.set_num_threads(min(n, nb.config.NUMBA_NUM_THREADS))
