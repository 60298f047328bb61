"""Stability under sensor noise (``dbstereo evaluate --data stability:SPEC``).

Why: a robot standing still sees the same scene with fresh sensor noise and a pixel or two of
jitter every frame; an answer that moves with the noise is phantom obstacles to a planner, and
accuracy on one clean picture never shows it. Two measurements, beside SGBM 3-way on the same
frames:

- **Flicker.** Per pair, a static sequence of ``len(JITTER)`` frames: frame t shifts both views by
  the whole pixels ``JITTER[t]`` and adds fresh Gaussian noise (``sigma`` grey levels, independent
  per view and pixel). Each answer is shifted back; the share of pixels whose disparity moves by
  more than 1 px between consecutive frames is counted on all pixels and on the textured ones
  (where SGBM answers in both frames).
- **Noise cost.** bad-2 at sigma 0, 2 and 4 on the pairs with dense ground truth, the mean over
  ``NOISE_DRAWS`` draws of the noise at each sigma. One draw is not a measurement: on one pair,
  draws of the same sigma lie further apart than most settings being compared (the summary's
  ``noise_bad2_span`` says how far).
- **Shift cost.** bad-2 on the same pairs moved by each of the sequence's whole-pixel shifts,
  without noise: mean, lowest and highest. A network that answers on a 1/4 grid is not the
  same function of the scene at each of the grid's phases, so a single unshifted figure is one
  draw of that too.

SPEC is ``rig:DIR`` (a rig's raw pairs, rectified with its calibration as ``rig-corners:`` does)
or any ``--data`` spec of pairs with ground truth (``middlebury:PATH``, ``synthetic``, ...).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .data.camera import shifted
from .metrics import gt_valid, stereo_metrics
from .sgbm import fill_holes, sgbm_disparity

Predictor = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None]]

# (dx, dy) of each frame of a static sequence.
JITTER = ((0, 0), (1, 0), (0, 1), (-1, 1), (2, -1), (0, -2), (-2, 0), (1, 2))
SIGMA = 2.0
NOISE_SIGMAS = (0.0, 2.0, 4.0)
NOISE_DRAWS = 8
MOVED_PX = 1.0
PREFIX = "stability:"


def noisy(img: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """uint8 (H, W, 3) plus Gaussian noise of ``sigma`` grey levels per pixel; a grey image (three
    equal channels, as a grey camera's pixels reach the service) gets one noise plane."""
    if sigma <= 0:
        return img
    grey = bool((img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all())
    shape = img.shape[:2] + (1,) if grey else img.shape
    n = rng.normal(0.0, sigma, size=shape).astype(np.float32)
    return np.clip(img.astype(np.float32) + n + 0.5, 0, 255).astype(np.uint8)


def frame(left: np.ndarray, right: np.ndarray, t: int, sigma: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame t of the static sequence: both views moved by JITTER[t], each with its own noise."""
    dx, dy = JITTER[t]
    moved = shifted({"left": left, "right": right}, dy, dx)
    rng = np.random.default_rng([seed, t])
    return noisy(moved["left"], sigma, rng), noisy(moved["right"], sigma, rng)


def noisy_moving(seq: list[dict[str, np.ndarray]], seed: int, sigma: float = SIGMA) -> list[tuple[np.ndarray, np.ndarray]]:
    """The views of a moving sequence (data/sequence.py), frame t with its own noise per view,
    seeded by (``seed``, t): the frames the stream's lag is measured on (bench.stream,
    bench.prior_sweep, tests/test_stream.py), the same in each."""
    out = []
    for t, f in enumerate(seq):
        rng = np.random.default_rng([seed, t, 7])
        out.append((noisy(f["left"], sigma, rng), noisy(f["right"], sigma, rng)))
    return out


def back(disp: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame t's answer in the first frame's pixels, and where it exists there."""
    return unshift(disp, JITTER[t])


def unshift(disp: np.ndarray, shift: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """An answer on views moved by ``shift`` (dx, dy) in the unmoved views' pixels, and where it
    exists there."""
    dx, dy = shift
    out = shifted({"d": disp.astype(np.float32), "valid": np.ones(disp.shape, bool)}, -dy, -dx)
    return out["d"], out["valid"]


def moved_share(prev: np.ndarray, cur: np.ndarray, mask: np.ndarray) -> tuple[int, int]:
    """(pixels of ``mask`` whose disparity moved by more than MOVED_PX, pixels of ``mask``); a
    pixel valid in one frame and invalid (NaN) in the other counts as moved."""
    a, b = prev[mask], cur[mask]
    moved = ~(np.abs(a - b) <= MOVED_PX)
    return int(moved.sum()), int(mask.sum())


def _sgbm_range(gt: np.ndarray | None, max_disparity: int) -> int:
    if gt is None:
        return max_disparity
    ok = gt_valid(gt, max_disparity)
    return int(np.ceil(gt[ok].max() / 16) * 16) if ok.any() else max_disparity


def sequence_flicker(predict: Predictor | None, left: np.ndarray, right: np.ndarray, num_disparities: int,
                     sigma: float, seed: int) -> dict:
    """Counts of moved pixels over one static sequence: model on all and on textured pixels,
    SGBM on the textured ones."""
    counts = {"model_all": [0, 0], "model_textured": [0, 0], "sgbm_textured": [0, 0]}
    prev = None
    for t in range(len(JITTER)):
        fl, fr = frame(left, right, t, sigma, seed)
        gl, gr = cv2.cvtColor(fl, cv2.COLOR_RGB2GRAY), cv2.cvtColor(fr, cv2.COLOR_RGB2GRAY)
        sg, inside = back(sgbm_disparity(gl, gr, num_disparities), t)
        md = back(predict(fl, fr)[0], t)[0] if predict else None
        if prev is not None:
            p_sg, p_in, p_md = prev
            both = inside & p_in
            textured = both & np.isfinite(sg) & np.isfinite(p_sg)
            for key, (a, b, mask) in {"sgbm_textured": (p_sg, sg, textured),
                                      "model_all": (p_md, md, both), "model_textured": (p_md, md, textured)}.items():
                if a is None or b is None:
                    continue
                moved, total = moved_share(a, b, mask)
                counts[key][0] += moved
                counts[key][1] += total
        prev = (sg, inside, md)
    return counts


def _bad2(predict: Predictor | None, left: np.ndarray, right: np.ndarray, gt: np.ndarray, valid: np.ndarray,
          max_disparity: int, num_disparities: int) -> dict[str, float]:
    """bad-2 of the model (where there is one) and of SGBM (holes filled) on one pair."""
    out = {}
    if predict:
        out["model"] = stereo_metrics(predict(left, right)[0], gt, max_disparity, valid)["bad2"]
    gl, gr = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    out["sgbm_filled"] = stereo_metrics(fill_holes(sgbm_disparity(gl, gr, num_disparities)), gt, max_disparity,
                                        valid)["bad2"]
    return out


def noise_cost(predict: Predictor | None, left: np.ndarray, right: np.ndarray, gt: np.ndarray, valid: np.ndarray,
               max_disparity: int, seed: int, draws: int = NOISE_DRAWS) -> dict:
    """bad-2 of the model and of SGBM (holes filled) at each of NOISE_SIGMAS on noisy views, one
    value per draw of the noise (a single one at sigma 0, where there is none)."""
    nd = _sgbm_range(gt, max_disparity)
    out: dict = {"model": {}, "sgbm_filled": {}}
    for sigma in NOISE_SIGMAS:
        for draw in range(draws if sigma > 0 else 1):
            rng = np.random.default_rng([seed, int(sigma * 10), 99, draw])
            for who, bad2 in _bad2(predict, noisy(left, sigma, rng), noisy(right, sigma, rng), gt, valid,
                                   max_disparity, nd).items():
                out[who].setdefault(f"{sigma:g}", []).append(bad2)
    return out


def shift_cost(predict: Predictor | None, left: np.ndarray, right: np.ndarray, gt: np.ndarray, valid: np.ndarray,
               max_disparity: int, unshifted: dict | None = None) -> dict:
    """bad-2 of the model and of SGBM (holes filled) on the pair moved by each of JITTER's shifts
    (no noise), against the ground truth moved alike: one value per shift. ``unshifted``
    ({who: bad-2} on the pair as it is: noise_cost's sigma 0) stands for the (0, 0) shift
    instead of running the pair again."""
    nd = _sgbm_range(gt, max_disparity)
    out: dict = {"model": {}, "sgbm_filled": {}}
    for dx, dy in JITTER:
        if (dx, dy) == (0, 0) and unshifted is not None:
            found = unshifted
        else:
            s = shifted({"left": left, "right": right, "gt": gt, "valid": valid}, dy, dx)
            found = _bad2(predict, s["left"], s["right"], s["gt"], s["valid"], max_disparity, nd)
        for who, bad2 in found.items():
            out[who].setdefault("0", []).append(bad2)
    return out


def draw_summary(costs: list[dict], who: str) -> tuple[dict, dict]:
    """Over the pairs' noise_cost()s or shift_cost()s: each key's mean over pairs and draws, and
    the lowest and highest draw of the pairs' mean (how far one draw could have put it)."""
    mean: dict = {}
    span: dict = {}
    for k in costs[0][who]:
        per_draw = np.mean([c[who][k] for c in costs], axis=0)  # (draws,): the pairs' mean per draw
        mean[k], span[k] = float(per_draw.mean()), [float(per_draw.min()), float(per_draw.max())]
    return mean, span


def _pairs(spec: str, count: int, height: int, width: int, max_disparity: int, split: str):
    """(name, left RGB, right RGB, gt or None, valid or None) for each pair of the spec."""
    if spec.startswith("rig:"):
        from .rig_corners import rectified_pairs

        named, rectified, *_ = rectified_pairs(Path(spec.removeprefix("rig:")))
        for (pid, _, _), (rl, rr) in zip(named, rectified, strict=True):
            yield f"rig-{pid}", cv2.cvtColor(rl, cv2.COLOR_GRAY2RGB), cv2.cvtColor(rr, cv2.COLOR_GRAY2RGB), None, None
        return
    from .data.datasets import parse_spec

    for src in parse_spec(spec, split=split, count=count, height=height, width=width, max_disparity=max_disparity):
        for i in range(len(src)):
            s = src[i]
            yield f"{src.name}-{i}", s["left"], s["right"], s["disparity"], s["valid"]


def _share(counts: list[int]) -> float:
    return float(counts[0] / counts[1] * 100) if counts[1] else float("nan")


def evaluate_stability(predict: Predictor | None, spec: str, count: int = 10, height: int = 384, width: int = 768,
                       max_disparity: int = 192, split: str = "test", sigma: float = SIGMA,
                       noise_draws: int = NOISE_DRAWS) -> dict:
    """{"summary", "per_image"} in evaluate()'s shape: flicker and noise cost, model and SGBM."""
    rows, totals = [], {"model_all": [0, 0], "model_textured": [0, 0], "sgbm_textured": [0, 0]}
    costs: list[dict] = []
    shifts: list[dict] = []
    t0 = time.perf_counter()
    for n, (name, left, right, gt, valid) in enumerate(_pairs(spec, count, height, width, max_disparity, split)):
        counts = sequence_flicker(predict, left, right, _sgbm_range(gt, max_disparity), sigma, seed=n)
        for k, (moved, total) in counts.items():
            totals[k][0] += moved
            totals[k][1] += total
        row: dict = {"pair": name, **{f"{k}_percent": _share(v) for k, v in counts.items()}}
        if gt is not None:
            costs.append(noise_cost(predict, left, right, gt, valid, max_disparity, seed=n, draws=noise_draws))
            row["noise_bad2"] = {who: {k: float(np.mean(v)) for k, v in d.items()} for who, d in costs[-1].items()}
            unshifted = {who: d["0"][0] for who, d in costs[-1].items() if d}
            shifts.append(shift_cost(predict, left, right, gt, valid, max_disparity, unshifted))
            row["shift_bad2"] = {who: d["0"] for who, d in shifts[-1].items() if d}
        rows.append(row)
    summary: dict = {"pairs": len(rows), "data": PREFIX + spec, "split": split, "size": [height, width],
                     "max_disparity": max_disparity, "frames": len(JITTER), "sigma": sigma,
                     "noise_draws": noise_draws if costs else 0,
                     "seconds": time.perf_counter() - t0}
    if predict:
        summary["model"] = {"flicker_all_percent": _share(totals["model_all"]),
                            "flicker_textured_percent": _share(totals["model_textured"])}
    summary["sgbm"] = {"flicker_textured_percent": _share(totals["sgbm_textured"])}
    if costs:
        for who in ("model", "sgbm_filled") if predict else ("sgbm_filled",):
            (noise, noise_span), (shift, shift_span) = draw_summary(costs, who), draw_summary(shifts, who)
            summary.setdefault("sgbm" if who == "sgbm_filled" else who, {}).update(
                noise_bad2=noise, noise_bad2_span=noise_span, shift_bad2=shift["0"], shift_bad2_span=shift_span["0"])
    return {"summary": summary, "per_image": rows}


def format_stability(summary: dict) -> str:
    lines = [f"{'method':<34}{'flicker all %':>15}{'flicker textured %':>20}"
             + "".join(f"{'bad-2 s=' + k:>12}" for k in summary.get("sgbm", {}).get("noise_bad2", {}))]
    lines.append("-" * len(lines[0]))
    for key, title in (("model", summary.get("model_name", "model")), ("sgbm", "SGBM 3-way")):
        if key not in summary:
            continue
        m = summary[key]
        all_ = m.get("flicker_all_percent")
        lines.append(f"{title:<34}{('-' if all_ is None else f'{all_:.2f}'):>15}{m['flicker_textured_percent']:>20.2f}"
                     + "".join(f"{v:>12.2f}" for v in m.get("noise_bad2", {}).values()))
    draws = summary.get("noise_draws", 0)
    lines.append(f"pairs: {summary['pairs']}  data: {summary['data']}  {summary['frames']} frames, sigma "
                 f"{summary['sigma']:g}, moved = |change| > {MOVED_PX:g} px; bad-2 in % (SGBM holes filled)"
                 + (f", the mean of {draws} noise draws" if draws else ""))
    for key, title in (("model", "model"), ("sgbm", "SGBM")):
        span = summary.get(key, {}).get("noise_bad2_span", {})
        if draws > 1 and span:
            lines.append(f"{title} bad-2 of one draw: " + ", ".join(
                f"s={k} {lo:.2f}-{hi:.2f}" for k, (lo, hi) in span.items() if float(k) > 0))
        if "shift_bad2" in summary.get(key, {}):
            lo, hi = summary[key]["shift_bad2_span"]
            lines.append(f"{title} bad-2 over the {len(JITTER)} shifts, no noise: {summary[key]['shift_bad2']:.2f} "
                         f"(one shift {lo:.2f}-{hi:.2f})")
    return "\n".join(lines)
