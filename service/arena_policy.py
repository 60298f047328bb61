"""Which inference runs give their memory arena back afterwards.

onnxruntime's CPU arena keeps what a run allocated. Keeping it for every size would leave the
process gigabytes bigger for good after one huge request; giving it back after every run
larger than the warm-up shape made every frame of a camera larger than 640x480 re-allocate
(1.3-1.5x the time per pair). The policy in between: sizes a model is expected to see stay
resident (the warm-up shapes, and the image sizes of the rigs in ``DBSTEREO_RIGS_DIR``, which
are warmed up too), a size that comes back ``adopt_after`` times among the last ``window``
runs is adopted up to ``adopt_max_pixels``, and any other run larger than the resident ones
gives its memory back."""

from __future__ import annotations

import logging
import threading
from collections import Counter, deque

log = logging.getLogger("dbstereo.service")


class ArenaPolicy:
    def __init__(self, resident_pixels: int, adopt_after: int, adopt_max_pixels: int, window: int = 64) -> None:
        self.resident_pixels = resident_pixels
        self.adopt_after, self.adopt_max_pixels = adopt_after, adopt_max_pixels
        self._recent: deque[int] = deque(maxlen=window)
        self._counts: Counter[int] = Counter()
        self.adopted: list[int] = []
        self._lock = threading.Lock()

    def shrink_after(self, pixels: int) -> bool:
        """Whether the run of a batch of ``pixels`` (batch x padded H x W) should give its arena
        back; counts the run towards adopting its size."""
        if pixels <= self.resident_pixels:
            return False
        with self._lock:
            if len(self._recent) == self._recent.maxlen:
                old = self._recent[0]
                self._counts[old] -= 1
                if not self._counts[old]:
                    del self._counts[old]
            self._recent.append(pixels)
            self._counts[pixels] += 1
            if self.adopt_after and self._counts[pixels] >= self.adopt_after and pixels <= self.adopt_max_pixels:
                self.resident_pixels = pixels
                self.adopted.append(pixels)
                log.info("arena: %d padded pixels came back %d times: kept resident from now on", pixels,
                         self._counts[pixels])
                return False
        return True
