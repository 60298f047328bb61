"""Response format from the ``format`` field or the Accept header (RFC 9110 quality values)."""

from __future__ import annotations

import math

from .problems import Problem

# Media type (or range) -> format, for the routes that return maps.
MAPS = {"image/png": "png16", "application/x-npy": "npy", "application/octet-stream": "npy",
        "application/x-npz": "npz", "image/*": "png16", "*/*": "png16", "application/*": "npy"}
# /v1/pointcloud's one format.
PLY = {"application/x-ply": "ply", "application/*": "ply", "*/*": "ply"}
# How much of a refused Accept header the 406 repeats.
_ECHO = 80


def _quality(params: list[str]) -> float:
    """The item's q (1 if absent); a malformed or out-of-range q (``q=inf``, ``q=2``) makes the
    item count as not acceptable."""
    for p in params:
        if p.lower().startswith("q="):
            try:
                q = float(p[2:])
            except ValueError:
                return 0.0
            return q if math.isfinite(q) and 0.0 <= q <= 1.0 else 0.0
    return 1.0


def choose_format(explicit: str | None, accept: str | None, offered: dict[str, str] = MAPS,
                  default: str = "png16") -> str:
    if explicit:
        return explicit
    if not accept or not accept.strip():
        return default
    best: tuple[float, int, str] | None = None
    for order, item in enumerate(accept.split(",")):
        media, *params = (p.strip() for p in item.split(";"))
        q = _quality(params)
        fmt = offered.get(media.lower())
        if fmt and q > 0 and (best is None or (q, -order) > (best[0], best[1])):
            best = (q, -order, fmt)
    if best is None:
        shown = accept if len(accept) <= _ECHO else accept[:_ECHO] + "..."
        media = ", ".join(m for m in offered if "*" not in m)
        raise Problem("not-acceptable", f"cannot produce {shown!r}; use {media}")
    return best[2]
