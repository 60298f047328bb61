"""The wide-range pass: the same network on the pair at half resolution, where its cost volume
reaches twice as far, and the rule that merges that answer into the full-resolution one.

Why: the cost volume ends at ``max_disparity`` (192 px), and in the upper part of that range,
where training saw few scenes, the full-resolution answer fails on near objects. On a real rig's
chessboard held 0.4-0.8 m away (100-180 px), the tiny model matched whole boards one pattern
period off (median corner error 1.41 px, 40.7 % of corners off by more than 3 px). At half
resolution the same boards lie at 50-90 px, inside the range the network knows well, and it
gets them right (0.48 px, 3.4 %), but half resolution loses detail everywhere else. The period
of a repetitive pattern is a global decision; this is the coarse full-range proposal with the
weights the model already has, no second network.

The merge: the full-resolution answer stands wherever the half-resolution one agrees with it
(within ``tolerance_px``) or lies in the lower part of the full pass's range (below
``trust_full_below_px``, by default half of ``max_disparity``, where the full pass is reliable and
sharper). Elsewhere, a near surface the full pass got wrong or could not reach, the
half-resolution answer replaces it. The confidence is the product of both passes' confidences
where they agree (a pixel is sure only where both scales are), cut to ``disagreement_weight`` of
that where they disagree and the full answer stands: two scales that see different surfaces
there are a sign of ambiguity (on the validation sets this ranked errors better than the product
alone). Where the half-resolution answer replaces the full one, its own confidence is the
pixel's: the full pass's confidence is about the answer that was thrown away, and on a near
repetitive target it is often high exactly where that answer is a period off (on the rig's
corners, the s model's 80 % most confident kept 3 of its 6 corners off by > 3 px with the
product, none with the half pass's own confidence).

The full pass's side of the merge is the network's answer before the stage, and the stage runs
once, on the merged map (``executor.StereoRuntime.run``, on every provider): where the half pass
took over, the full-resolution stage refines its answer (on the rig's corners, tiny's median
error 0.475 -> 0.320 px, > 3 px 3.1 -> 1.0 %, for the same work). Plain numpy and OpenCV: no
torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

# The pass runs at 1/SCALE of the request's working resolution in each direction.
SCALE = 2
# The gate's margin below trust_full_below_px (WideRange.wanted): 80 px for a 192 px network.
GATE_MARGIN_PX = 16.0


@dataclass(frozen=True)
class WideRange:
    """The merge's settings, as the manifest's ``wide_range`` entry records them."""

    trust_full_below_px: float
    tolerance_px: float = 3.0
    disagreement_weight: float = 0.25
    scale: int = SCALE
    # With the native stage: whether the half pass's answer is refined by the stage at half
    # resolution before the merge (the merged map is refined at full resolution either way).
    refine_half: bool = True
    # The gate (``wanted``): the half pass runs only where at least ``gate_share`` of a pair's
    # full-pass pixels lie at ``gate_px`` or beyond. None: it runs on every pair.
    gate_px: float | None = None
    gate_share: float = 0.005

    @classmethod
    def for_max_disparity(cls, max_disparity: float, gated: bool = False) -> WideRange:
        trust = float(max_disparity) / 2
        return cls(trust_full_below_px=trust, gate_px=trust - GATE_MARGIN_PX if gated else None)

    def wanted(self, full_disparity: np.ndarray) -> bool:
        """Whether the half pass may change this batch's answer ((B, H, W) full-pass disparity).
        The merge replaces only pixels the half pass puts at ``trust_full_below_px`` or beyond;
        a pair whose full pass has (almost) nothing within ``GATE_MARGIN_PX`` of that has no near
        surface to find. A near surface the full pass got wrong still shows there: on the real
        rig's 13 pairs (boards at 100-180 px) 19-46 % of the full pass's pixels lie at 96 px or
        more, on Aloe (nothing beyond 96 px) none do (``python -m bench.wide_range_gate``)."""
        if self.gate_px is None:
            return True
        flat = full_disparity.reshape(full_disparity.shape[0], -1)
        return bool(((flat >= np.float32(self.gate_px)).mean(axis=1) >= self.gate_share).any())

    @classmethod
    def from_manifest(cls, entry: dict) -> WideRange:
        settings = cls(**entry)
        if settings.scale != SCALE:
            raise ValueError(f"wide_range.scale {settings.scale}: only {SCALE} is implemented")
        return settings

    def to_manifest(self) -> dict:
        return asdict(self)


def downsample_views(views: np.ndarray) -> np.ndarray:
    """(B, C, H, W) with even H, W -> (B, C, H/2, W/2): the mean of each 2x2 block (OpenCV's
    area resize, plane by plane: the same floats as numpy's mean over the blocks, 20x faster)."""
    b, c, h, w = views.shape
    out = np.empty((b, c, h // 2, w // 2), np.float32)
    for i in range(b):
        for j in range(c):
            out[i, j] = cv2.resize(np.ascontiguousarray(views[i, j], dtype=np.float32), (w // 2, h // 2),
                                   interpolation=cv2.INTER_AREA)
    return out


def upsample(maps: np.ndarray, height: int, width: int) -> np.ndarray:
    """(B, h, w) -> (B, height, width), bilinear (pixel centres aligned)."""
    return np.stack([cv2.resize(m, (width, height), interpolation=cv2.INTER_LINEAR) for m in maps])


def merge(full: list[np.ndarray], half: list[np.ndarray], settings: WideRange) -> list[np.ndarray]:
    """[disparity, confidence?] of the full pass and of the half pass (each (B, H, W) and
    (B, H/2, W/2), disparity in its own pass's pixels) -> the merged [disparity, confidence?]."""
    height, width = full[0].shape[1:]
    wide = upsample(half[0], height, width) * np.float32(width / half[0].shape[2])
    disagree = np.abs(full[0] - wide) > np.float32(settings.tolerance_px)
    replace = disagree & (wide >= np.float32(settings.trust_full_below_px))
    out = [np.where(replace, wide, full[0]).astype(np.float32)]
    if len(full) > 1:
        conf_half = upsample(half[1], height, width)
        both = full[1] * conf_half
        conf = np.where(disagree, both * np.float32(settings.disagreement_weight), both)
        out.append(np.where(replace, conf_half, conf).astype(np.float32))
    return out
