"""The temporal prior of a stream (service/streams.py): the previous answer holds where the scene
did not change, and gives way at once where it did.

Why: a robot standing still sees fresh sensor noise and a pixel or two of jitter every frame,
and the network's answer moves with them (tiny 3.5.0: 13.3 % of Aloe's textured pixels by more
than 1 px between frames; SGBM 3-way 0.67 %). Between two frames of one stream most pixels see
the same surface. So:

1. **Motion.** Dense optical flow from the previous to the current left view (OpenCV's DIS,
   its fastest preset: 7 ms at 640x480); its median is the camera's motion, which moves the
   previous view and answer onto the current frame. Where the image is weakly textured (mean
   gradient under ``weak_gradient`` grey levels per pixel), a pixel whose flow differs from it by
   more than ``motion_px`` moved on its own: there a moved surface can look unchanged. Where the
   texture is strong the grey test below decides (the flow of a repetitive pattern can be a
   period off on a static frame).
2. **Where the image changed.** The mean absolute grey difference between the current view and
   the moved previous one over a ``WINDOW`` x ``WINDOW`` window; under ``change_grey`` levels,
   and not moving on its own, the pixel is static (sensor noise of sigma 2 gives about 2.3
   there; a surface that moved or appeared gives tens).
3. **The update.** In static pixels the answer moves towards the new one by at most ``slew_px``
   per frame: a noise flip, which comes and goes, moves it by half a pixel, a persistent change
   still arrives. A static pixel is released at once where the new answer agrees (within
   ``agree_px``) with the previous frame's own and lies more than ``jump_px`` from the held one,
   or agrees (within ``agree3_px``) with the last two frames' own and lies more than
   ``jump3_px`` from it: the held answer was the error (a surface that left, a gross miss that
   the network has since corrected); a noise flip rarely repeats itself. It is released too
   where the last three frames' own answers lie on a line (steps of at least ``trend_min_px``,
   the new one within ``trend_agree_px`` of the line), over at least ``trend_region`` of the
   window, and the new answer lies more than ``trend_px`` from the held one: a surface
   approaching or receding, whose image hardly changes (its disparity grows by 2 px a frame
   while the slew follows at half a pixel). Everywhere else the new answer stands as it is, so
   real motion is not lagged.
4. **Reset.** Where the camera moved by more than ``max_shift_px`` or less than
   ``min_static_share`` of the pixels are static, the scene changed; where less than
   ``lost_share`` of the frame has the network's confidence at 0.5 or more, the network is
   lost (a fine periodic wall: its answers there are guesses, good in one frame and bad in the
   next, and holding one trades a good frame for a bad one). Either way the new answer stands
   everywhere and becomes the prior.

The first frame of a stream is the single request's answer, untouched. Torch-free (numpy,
OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

WINDOW = 7


@dataclass(frozen=True)
class PriorSettings:
    """The prior's thresholds, chosen on a mix (``python -m bench.prior_sweep``: the rig's and
    Aloe's jittered static sequences for flicker, 16 of the generator's moving sequences for lag;
    ``python -m bench.stream`` checks them through the service)."""

    change_grey: float = 4.0
    slew_px: float = 0.5
    max_shift_px: float = 16.0
    motion_px: float = 1.0
    weak_gradient: float = 8.0
    agree_px: float = 1.0
    jump_px: float = 12.0
    agree3_px: float = 2.0
    jump3_px: float = 3.0
    min_static_share: float = 0.3
    trend_px: float = 1.5
    trend_agree_px: float = 1.0
    trend_min_px: float = 0.5
    trend_region: float = 0.5
    lost_share: float = 0.3


@dataclass
class PriorStep:
    """What the prior did to one frame: the camera shift it found (x, y px), the share of static
    pixels, and whether it reset."""

    shift: tuple[float, float]
    static_share: float
    reset: bool


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey of an RGB or grey uint8 image."""
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    return (image[..., 0] if image.ndim == 3 else image).astype(np.float32)


def _moved(a: np.ndarray, dx: float, dy: float, nearest: bool = False) -> np.ndarray:
    """``a`` with its content moved by (dx, dy) px; what comes into view is NaN. ``nearest`` for
    disparity maps: a sub-pixel shift must not blend a near surface into a far one at an edge."""
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
    return cv2.warpAffine(a, m, (a.shape[1], a.shape[0]), flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


class TemporalPrior:
    """One stream's prior: feed each frame's left view and answer, in order."""

    def __init__(self, settings: PriorSettings | None = None) -> None:
        self.settings = settings or PriorSettings()
        self._grey: np.ndarray | None = None
        self._disp: np.ndarray | None = None
        # The last two frames' own answers, before the prior, in the last frame's pixels.
        self._raw: np.ndarray | None = None
        self._raw2: np.ndarray | None = None
        self._flow = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        self._lost = False  # the last judgement: the network lost on most of the frame

    def reset(self) -> None:
        self._grey = self._disp = self._raw = self._raw2 = None
        self._lost = False

    def _motion(self, prev: np.ndarray, cur: np.ndarray) -> tuple[float, float, np.ndarray]:
        """The camera's shift (x, y px) and, per pixel, how far the flow departs from it."""
        a, b = (np.clip(g, 0, 255).astype(np.uint8) for g in (prev, cur))
        flow = np.asarray(self._flow.calc(a, b, np.zeros((*a.shape, 2), np.float32)), dtype=np.float32)
        dx, dy = float(np.median(flow[..., 0])), float(np.median(flow[..., 1]))
        # Whole-pixel motion (jitter, a vibrating mount) is found to a few hundredths: snap it, so
        # the moved answer is the previous one exactly, not an interpolation across depth edges.
        dx, dy = (float(round(v)) if abs(v - round(v)) < 0.15 else v for v in (dx, dy))
        return dx, dy, np.hypot(flow[..., 0] - dx, flow[..., 1] - dy)

    def update(self, left: np.ndarray, disparity: np.ndarray, confidence: np.ndarray | None = None
               ) -> tuple[np.ndarray, PriorStep]:
        """The frame's answer with the prior applied, and what the prior did. ``left``: the
        frame's left view (uint8, the answer's size); ``disparity``: (H, W) float32, NaN invalid;
        ``confidence``: the network's, (H, W) in [0, 1] (without it the last frame's judgement of
        whether the network is lost stands)."""
        s = self.settings
        cur = grey(left)
        if confidence is not None:
            self._lost = float((np.nan_to_num(confidence) >= 0.5).mean()) < s.lost_share
        prev_grey, prev_disp = self._grey, self._disp
        if prev_grey is None or prev_disp is None or prev_grey.shape != cur.shape:
            return self._keep(cur, disparity, PriorStep((0.0, 0.0), 0.0, True))
        dx, dy, own_motion = self._motion(prev_grey, cur)
        if max(abs(dx), abs(dy)) > s.max_shift_px:
            return self._keep(cur, disparity, PriorStep((dx, dy), 0.0, True))
        moved_grey, moved_disp = _moved(prev_grey, dx, dy), _moved(prev_disp, dx, dy, nearest=True)
        diff = np.abs(cur - moved_grey)
        seen = np.isfinite(diff)
        # The window's mean over the pixels the previous frame saw: next to what came into view
        # the change is judged on the rest of the window, not on the missing part.
        weight = cv2.blur(seen.astype(np.float32), (WINDOW, WINDOW))
        change = cv2.blur(np.where(seen, diff, 0.0).astype(np.float32), (WINDOW, WINDOW)) / np.maximum(weight, 1e-6)
        gradient = cv2.blur(np.abs(cv2.Sobel(cur, cv2.CV_32F, 1, 0, ksize=1))
                            + np.abs(cv2.Sobel(cur, cv2.CV_32F, 0, 1, ksize=1)), (WINDOW, WINDOW))
        # The window's mean departure: one stray flow vector in a flat region is not a moving surface.
        own_motion = cv2.blur(own_motion.astype(np.float32), (WINDOW, WINDOW))
        moving = (own_motion > np.float32(s.motion_px)) & (gradient < np.float32(s.weak_gradient))
        static = (seen & (change < np.float32(s.change_grey)) & ~moving
                  & np.isfinite(moved_disp) & np.isfinite(disparity))
        share = float(static.mean())
        if self._lost:
            # The network is lost on most of the frame (a fine periodic wall): its answers are
            # guesses, good in one frame and bad in the next, and holding one trades a good frame
            # for a bad one. The new answer stands, as after a scene change.
            return self._keep(cur, disparity, PriorStep((dx, dy), share, True))
        if share < s.min_static_share:
            return self._keep(cur, disparity, PriorStep((dx, dy), share, True))
        slew = np.float32(s.slew_px)
        held = moved_disp + np.clip(disparity - moved_disp, -slew, slew)
        hold = static
        raw2 = None
        if self._raw is not None and self._raw.shape == disparity.shape:
            # The new answer agrees with the last frame's own (two frames), or with the last two
            # frames' (three), and not with the held answer: the held one was the error (a surface
            # that left, a gross miss the network has since corrected), not the new one.
            agree = np.float32(s.agree_px)
            moved_raw = _moved(self._raw, dx, dy, nearest=True)
            twice = np.abs(disparity - moved_raw) <= agree
            off = np.abs(disparity - moved_disp)
            confirmed = twice & (off > np.float32(s.jump_px))
            if self._raw2 is not None and self._raw2.shape == disparity.shape:
                agree3 = np.float32(s.agree3_px)
                moved_raw2 = _moved(self._raw2, dx, dy, nearest=True)
                thrice = ((np.abs(disparity - moved_raw) <= agree3)
                          & (np.abs(disparity - moved_raw2) <= agree3))
                confirmed |= thrice & (off > np.float32(s.jump3_px))
                if s.trend_px > 0:
                    # A steady trend: the last two frames' own answers and the new one step the same
                    # way by about the same amount (a surface approaching or receding); a noise flip
                    # goes back and forth, it does not continue a line.
                    step = moved_raw - moved_raw2
                    on_line = np.abs(disparity - (moved_raw + step)) <= np.float32(s.trend_agree_px)
                    steady = (np.abs(step) >= np.float32(s.trend_min_px)) & on_line
                    # A surface moves as a whole; noise makes a lone pixel look steady now and then.
                    steady &= cv2.blur(steady.astype(np.float32), (WINDOW, WINDOW)) >= np.float32(s.trend_region)
                    confirmed |= steady & (off > np.float32(s.trend_px))
            hold = hold & ~confirmed
            raw2 = moved_raw
        out = np.where(hold, held, disparity).astype(np.float32)
        self._raw, self._raw2 = disparity.astype(np.float32, copy=True), raw2
        return self._keep(cur, out, PriorStep((dx, dy), share, False))

    def _keep(self, cur: np.ndarray, out: np.ndarray, step: PriorStep) -> tuple[np.ndarray, PriorStep]:
        if step.reset:
            self._raw, self._raw2 = out.astype(np.float32, copy=True), None
        self._grey, self._disp = cur, out.astype(np.float32, copy=True)
        return out, step
