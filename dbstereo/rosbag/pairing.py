"""Left/right pairing by approximate time, as message_filters' ApproximateTime does for two
topics: each left frame is paired with the right frame nearest in stamp, where each is the
other's nearest and they are at most ``slop`` apart. Torch-free."""

from __future__ import annotations

import bisect
from dataclasses import dataclass


@dataclass(frozen=True)
class Pairing:
    pairs: list[tuple[int, int]]  # (left index, right index), in left order
    unmatched_left: int
    unmatched_right: int


def _nearest(stamps: list[int], t: int) -> int | None:
    """Index of the stamp in sorted ``stamps`` nearest to ``t`` (the earlier on a tie)."""
    if not stamps:
        return None
    i = bisect.bisect_left(stamps, t)
    if i == 0:
        return 0
    if i == len(stamps):
        return len(stamps) - 1
    return i - 1 if t - stamps[i - 1] <= stamps[i] - t else i


def pair_by_time(left: list[int], right: list[int], slop_ns: int) -> Pairing:
    """``left`` and ``right``: stamps in nanoseconds, each sorted. Mutual nearest neighbours
    within ``slop_ns``, so that a dropped frame on one side leaves its neighbour unmatched
    instead of shifting every later pair by one."""
    if any(b < a for a, b in zip(left, left[1:], strict=False)) or any(b < a for a, b in zip(right, right[1:], strict=False)):
        raise ValueError("stamps must be sorted")
    pairs = []
    for i, t in enumerate(left):
        j = _nearest(right, t)
        if j is None or abs(right[j] - t) > slop_ns:
            continue
        if _nearest(left, right[j]) == i:
            pairs.append((i, j))
    return Pairing(pairs, len(left) - len(pairs), len(right) - len(pairs))
