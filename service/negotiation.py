"""Response format from the ``format`` field or the Accept header."""

from __future__ import annotations

from .problems import Problem

_BY_MEDIA = {"image/png": "png16", "application/x-npy": "npy", "application/octet-stream": "npy",
             "application/x-npz": "npz",
             "image/*": "png16", "*/*": "png16", "application/*": "npy"}


def choose_format(explicit: str | None, accept: str | None) -> str:
    if explicit:
        return explicit
    if not accept or not accept.strip():
        return "png16"
    best: tuple[float, int, str] | None = None
    for order, item in enumerate(accept.split(",")):
        media, *params = (p.strip() for p in item.split(";"))
        q = 1.0
        for p in params:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        fmt = _BY_MEDIA.get(media.lower())
        if fmt and q > 0 and (best is None or (q, -order) > (best[0], best[1])):
            best = (q, -order, fmt)
    if best is None:
        raise Problem("not-acceptable", f"cannot produce {accept!r}; use image/png, application/x-npy or application/x-npz")
    return best[2]
