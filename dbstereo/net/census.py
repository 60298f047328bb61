"""A soft census cost for the guided stage (guided_matching.py): what sensor noise cannot flip.

Why: the stage's intensity and gradient differences on the contrast-normalised views move with
every grey level of noise, and where two hypotheses cost nearly the same (a depth edge, a
weakly textured patch) the noise decides between them in every frame: the stage then added to
the flicker the network leaves (bench.stability_split, "noise alone"). A census code says
instead which of a pixel and its neighbour is the brighter, which noise seldom changes; the
soft version, clip(difference / threshold, -1, 1), stays continuous so that it can be sampled
at fractional disparities like the intensities (one lerp per code along the row) and near-equal
pairs cost a little, not a whole bit. On the views already contrast-normalised (in units of
the local std), so the threshold means the same on dark and bright, flat and busy patches.

The constants (offsets, threshold, scale) are runtime/guided_settings.py's, which the native
stage (runtime/guided_kernels.py) reads too. Plain Pad, Slice, Sub, Clip, Abs and Add in the
exported graph.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from ..runtime.guided_settings import CENSUS_OFFSETS, CENSUS_SCALE, CENSUS_THRESHOLD


def census_codes(norm: torch.Tensor, unit: float = 1.0) -> torch.Tensor:
    """(B, 1, H, W) contrast-normalised grey (times ``unit``, as the stage scales it) ->
    (B, K, H, W) soft census codes, one per CENSUS_OFFSETS entry, edge-replicated at the borders."""
    h, w = norm.shape[-2:]
    p = max(max(abs(dy), abs(dx)) for dy, dx in CENSUS_OFFSETS)
    padded = F.pad(norm, (p, p, p, p), mode="replicate")
    inv = 1.0 / (CENSUS_THRESHOLD * unit)
    codes = [((padded[..., p + dy : p + dy + h, p + dx : p + dx + w] - norm) * inv).clamp(-1.0, 1.0)
             for dy, dx in CENSUS_OFFSETS]
    return torch.cat(codes, dim=1)


def census_cost(left_codes: torch.Tensor, right_codes: torch.Tensor,
                warp: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """(B, P, H, W): CENSUS_SCALE times the mean absolute difference of the left codes and the
    right codes warped by each of the P hypotheses (``warp`` takes one (B, 1, H, W) code plane
    to (B, P, H, W), as the stage warps its grey view)."""
    k = left_codes.shape[1]
    total = None
    for c in range(k):
        term = (left_codes[:, c : c + 1] - warp(right_codes[:, c : c + 1])).abs()
        total = term if total is None else total + term
    return total * (CENSUS_SCALE / k)
