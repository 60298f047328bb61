"""Training losses. The model's ``loss`` method combines these with the paper's weights."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def valid_mask(gt: torch.Tensor, max_disparity: float) -> torch.Tensor:
    """Pixels that supervise: finite and 0 < gt < max_disparity."""
    return torch.isfinite(gt) & (gt > 0) & (gt < max_disparity)


def masked_smooth_l1(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    if not mask.any():
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred[mask], gt[mask], reduction="mean")


def distribution_loss(logits: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
    """Cross-entropy of the 1/4-resolution candidate distribution against a narrow Gaussian
    around the ground truth (the unimodality prior): a direct signal that speeds convergence.

    logits: (B, D, h, w); gt and mask at full resolution (B, H, W).
    """
    d = logits.shape[1]
    h, w = logits.shape[-2:]
    stride = gt.shape[-1] // w
    gt4 = gt[:, stride // 2 :: stride, stride // 2 :: stride][:, :h, :w] / stride
    m4 = mask[:, stride // 2 :: stride, stride // 2 :: stride][:, :h, :w]
    if not m4.any():
        return logits.sum() * 0.0
    cand = torch.arange(d, dtype=logits.dtype, device=logits.device).view(1, d, 1, 1)
    target = torch.softmax(-((cand - torch.nan_to_num(gt4, 0.0).unsqueeze(1)) ** 2) / (2 * sigma**2), dim=1)
    nll = -(target * torch.log_softmax(logits, dim=1)).sum(dim=1)
    return nll[m4].mean()


def pair_overlap(h: int, w: int, dy: int, dx: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Where a pair's two renderings show the same scene, the second moved by (dy, dx): the
    first's (rows, columns) and the second's, so that first[a] and second[b] are the same pixels."""
    hh, ww = max(h - abs(dy), 0), max(w - abs(dx), 0)
    ya, yb, xa, xb = max(0, -dy), max(0, dy), max(0, -dx), max(0, dx)
    return (slice(ya, ya + hh), slice(xa, xa + ww)), (slice(yb, yb + hh), slice(xb, xb + ww))


def shift_consistency(pred: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Smooth L1 between two renderings of one scene, the second moved by whole pixels.

    pred: (B, H, W) with pairs (2k, 2k + 1); shift: (B, 2) integer (dy, dx) of each sample
    (the second of a pair carries its shift). Compares a[y, x] with b[y + dy, x + dx] where both
    exist: a network that follows sensor noise or the pixel grid pays for it here.
    """
    h, w = pred.shape[-2:]
    terms = []
    for k in range(0, pred.shape[0] - 1, 2):
        a, b = pair_overlap(h, w, *(int(v) for v in shift[k + 1]))
        terms.append(F.smooth_l1_loss(pred[k][a], pred[k + 1][b], reduction="mean"))
    if not terms:
        return pred.sum() * 0.0
    return torch.stack(terms).mean()


def distribution_consistency(logits: torch.Tensor, shift: torch.Tensor, width: int) -> torch.Tensor:
    """Total-variation distance between the two renderings' 1/4 candidate distributions.

    logits: (B, D, h, w) with pairs (2k, 2k + 1) as in ``shift_consistency``; ``width`` the
    full-resolution width. The second's distribution is resampled (bilinear) at the first's cell
    centres moved by the shift / stride; cells whose sample falls outside, and the border, are
    left out. A windowed regression follows the distribution's mode, which a disparity loss
    cannot hold when noise moves mass between two modes: this loss sees the mass move.
    """
    _, d, h, w = logits.shape
    stride = width / w
    p = torch.softmax(logits, dim=1)
    terms = []
    for k in range(0, logits.shape[0] - 1, 2):
        dy, dx = (float(v) / stride for v in shift[k + 1])
        ys = torch.arange(h, dtype=p.dtype, device=p.device) + dy
        xs = torch.arange(w, dtype=p.dtype, device=p.device) + dx
        grid = torch.stack(torch.meshgrid((2 * ys + 1) / h - 1, (2 * xs + 1) / w - 1, indexing="ij")[::-1], dim=-1)
        b = F.grid_sample(p[k + 1 : k + 2], grid.unsqueeze(0), mode="bilinear", align_corners=False)
        tv = 0.5 * (p[k] - b[0]).abs().sum(dim=0)
        inside = ((ys >= 0) & (ys <= h - 1)).view(h, 1) & ((xs >= 0) & (xs <= w - 1)).view(1, w)
        inside[[0, -1], :] = False
        inside[:, [0, -1]] = False
        terms.append(tv[inside].mean())
    if not terms:
        return logits.sum() * 0.0
    return torch.stack(terms).mean()


def anchor(pred: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Smooth L1 to a frozen reference model's answer on the same input (``--anchor``): a
    fine-tuning run for one property (stability) keeps what the reference already does well,
    instead of drifting off the real scenes that no training loss sees."""
    finite = torch.isfinite(reference)
    if not finite.any():
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred[finite], reference[finite], reduction="mean")


def paired_reference(first: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """The anchor's targets for consistency pairs (``--anchor-pairs``): (K, H, W) reference
    answers on each pair's first rendering -> (2K, H, W), the first's as it is and the second's
    the same answer moved by the pair's shift (NaN where the move leaves it undefined, which
    ``anchor`` skips).

    Why: a reference run on the second rendering gives its own answer there, which differs from
    the first's wherever the reference depends on where the scene lies on its grids; an anchor to
    it holds the run to that dependence, against the consistency. One target for both renderings
    asks for the same answer wherever the scene lies, and keeps the run near the reference.
    """
    out = []
    h, w = first.shape[-2:]
    for k in range(first.shape[0]):
        a, b = pair_overlap(h, w, *(int(v) for v in shift[2 * k + 1]))
        second = torch.full_like(first[k], float("nan"))
        second[b] = first[k][a]
        out += [first[k], second]
    return torch.stack(out)
