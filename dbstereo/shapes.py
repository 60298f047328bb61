"""The "HxW" text form of an image size (crops, warm-up shapes, benchmark sizes): one parser."""

from __future__ import annotations


def parse_hw(text: str) -> tuple[int, int]:
    """'384x768' -> (384, 768); ValueError for anything else."""
    h, sep, w = text.strip().lower().partition("x")
    if not (sep and h.isdigit() and w.isdigit() and int(h) > 0 and int(w) > 0):
        raise ValueError(f"{text!r} is not HxW (e.g. 480x640)")
    return int(h), int(w)
