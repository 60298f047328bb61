"""Camera rigs: the ones loaded at startup (GET /v1/rigs, /v1/rigs/{name}) and POST /v1/rectify,
which returns a raw pair in the rig's rectified frame without running a model."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

import cv2
import numpy as np
from fastapi import APIRouter, Depends, File, Form, Request, UploadFile
from fastapi.responses import Response

from ..contract import reject_unknown_fields
from ..deps import EngineDep, SettingsDep
from ..inference import budget_ms, until
from ..negotiation import choose_format
from ..outputs import encode_npz
from ..pipeline import check_calibration_size, decode_pair, plan_pair, rectify_pair
from ..problems import Problem
from ..schema import BINARY, PROBLEM
from .inference import CalibrationField, RigField, TimeoutHeader, calibration_of

router = APIRouter(tags=["rigs"], dependencies=[Depends(reject_unknown_fields)])


@router.get("/v1/rigs", summary="The camera rigs loaded at startup (DBSTEREO_RIGS_DIR)")
async def list_rigs(engine: EngineDep) -> dict:
    rigs = engine.rigs
    return {"rigs": [{"name": n, "digest": c.digest, "image_size": list(c.image_size), "units": c.units}
                     for n, c in sorted(rigs.by_name.items())], "unavailable": rigs.failures}


@router.get("/v1/rigs/{name}", responses={404: PROBLEM},
            summary="A rig's calibration and its rectified cameras (P1, P2, Q, size)")
async def get_rig(name: str, engine: EngineDep) -> dict:
    return await asyncio.get_running_loop().run_in_executor(engine.codec_pool, engine.rigs.describe, name)


# What /v1/rectify offers, by media type (negotiation.choose_format: quality values, 406 otherwise).
RECTIFIED = {"application/x-npz": "npz", "image/png": "png", "image/*": "png", "application/*": "npz", "*/*": "png"}

RECTIFY_RESPONSES: dict = {
    200: {"description": "The rectified pair: NPZ (Accept: application/x-npz; left, right uint8, Q, P1, P2) or a "
                         "side-by-side PNG with horizontal guide lines (for a person)",
          "content": {"application/x-npz": BINARY, "image/png": BINARY}},
    **{s: PROBLEM for s in (400, 404, 406, 413, 415, 422, 503, 504)},
}


def side_by_side(left: np.ndarray, right: np.ndarray) -> bytes:
    """Both views next to each other, a guide line every 32 rows: rows that match lie on one line."""
    both = np.concatenate([left, right], axis=1)
    if both.ndim == 2:
        both = cv2.cvtColor(both, cv2.COLOR_GRAY2BGR)
    else:
        both = np.ascontiguousarray(both[..., ::-1])
    if both.dtype != np.uint8:
        both = (both / 257).astype(np.uint8)
    for y in range(16, both.shape[0], 32):
        cv2.line(both, (0, y), (both.shape[1] - 1, y), (0, 255, 0), 1)
    return cv2.imencode(".png", both, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()


@router.post("/v1/rectify", response_class=Response, responses=RECTIFY_RESPONSES,
             summary="Rectify a raw pair with a rig's calibration (no model runs)")
async def rectify(request: Request, engine: EngineDep, settings: SettingsDep,
                  left: Annotated[UploadFile, File(description="Raw left image")],
                  right: Annotated[UploadFile, File(description="Raw right image, same size")],
                  rig: RigField = None, calibration: CalibrationField = None,
                  format: Annotated[str | None, Form(description="npz or png; overrides Accept")] = None,
                  timeout_ms: TimeoutHeader = None) -> Response:
    cal, headers = await calibration_of(request, engine, rig, calibration)
    if cal is None:
        raise Problem("missing-field", "give rig or calibration")
    if format is not None and format not in ("npz", "png"):
        raise Problem("invalid-parameter", f"format is npz or png, not {format!r}")
    want = choose_format(format, request.headers.get("accept"), RECTIFIED, default="png")
    t0 = time.perf_counter()
    deadline = request.state.arrived + budget_ms(settings.request_timeout_ms, timeout_ms) / 1000.0
    lb, rb = await left.read(), await right.read()
    plan = plan_pair(lb, rb, max_pixels=settings.max_pixels, max_side_limit=settings.max_side_limit, divisor=1,
                     max_side=None, scale=None, max_work_pixels=1 << 62)
    check_calibration_size(plan.size, cal.image_size)  # from the headers, before decoding
    # The same rules as inference: charged by pixels before decoding (503 past the budget), cut
    # at the deadline (504), on a thread of its own.
    reservation = engine.rectify_admission.reserve(plan.pixels)

    def work() -> tuple[bytes, float, float]:
        t1 = time.perf_counter()
        lv, rv = decode_pair(lb, rb, max_pixels=settings.max_pixels, max_side_limit=settings.max_side_limit,
                             max_jpeg_scans=settings.max_jpeg_scans)
        t2 = time.perf_counter()
        rl, rr, rect = rectify_pair(lv, rv, lambda: engine.rigs.cache.get(cal))
        t3 = time.perf_counter()
        if want == "npz":
            body = encode_npz({"left": rl, "right": rr, "Q": rect.q, "P1": rect.p_left, "P2": rect.p_right},
                              keep_dtype=True)
        else:
            body = side_by_side(rl, rr)
        return body, t2 - t1, t3 - t2

    try:
        body, decode_s, rectify_s = await until(deadline, "rectifying",
                                                asyncio.get_running_loop().run_in_executor(engine.rectify_pool, work))
    finally:
        reservation.release()
    total = time.perf_counter() - t0
    timing = f"decode;dur={decode_s * 1000:.1f}, rectify;dur={rectify_s * 1000:.1f}, total;dur={total * 1000:.1f}"
    return Response(body, media_type="application/x-npz" if want == "npz" else "image/png",
                    headers={"Server-Timing": timing, **headers})
