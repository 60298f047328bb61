"""Admission by cost: a per-model budget of padded pixels queued or in flight.

Why: the queue's count bound treats a 640x480 pair and a 4000x3000 one alike, though the big
one costs 40x the time and memory. The budget is charged from the image headers before any
pixel is decoded, so an overloaded model refuses at once (503 + Retry-After) instead of after
decoding, and the memory that queued work can hold is bounded.
"""

from __future__ import annotations

from .problems import Problem


class PixelBudget:
    """Used only from the event loop, so no lock."""

    def __init__(self, model: str, limit: int, retry_after_s: int) -> None:
        self.model, self.limit, self.retry_after = model, limit, retry_after_s
        self.used = 0

    def reserve(self, pixels: int) -> Reservation:
        # A pair bigger than the whole budget is still admitted when nothing else is held, so
        # every size that passes the pixel cap can be served (the working-resolution policy
        # keeps such pairs small anyway).
        if self.used and self.used + pixels > self.limit:
            raise Problem("queue-full", f"{self.model}: {self.used} padded pixels already queued or running "
                                        f"(budget {self.limit}); this pair needs {pixels}",
                          headers={"Retry-After": str(self.retry_after)})
        self.used += pixels
        return Reservation(self, pixels)


class Reservation:
    def __init__(self, budget: PixelBudget, pixels: int) -> None:
        self._budget, self.pixels = budget, pixels

    def release(self) -> None:
        if self.pixels:
            self._budget.used -= self.pixels
            self.pixels = 0
