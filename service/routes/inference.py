"""POST /v1/disparity, /v1/depth and /v1/pointcloud: parse the form, run the pair (inference.py),
encode the answer with the format's entry of an encoder table, attach timing and identity headers."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal, TypeVar

import numpy as np
from fastapi import APIRouter, Depends, File, Form, Header, Request, UploadFile
from fastapi.responses import Response

from dbstereo.calibration import Rectification

from ..codecs import depth_from_disparity, encode_depth_png, encode_disparity_png, encode_npy
from ..contract import reject_unknown_fields
from ..deps import EngineDep, SettingsDep
from ..engine import Engine
from ..inference import InferenceResult, PairRequest, infer_pair, until
from ..negotiation import PLY, choose_format
from ..outputs import (
    check_depth_parameters,
    check_reprojection,
    encode_color_png,
    encode_npz,
    encode_ply,
    mask_low_confidence,
    points_from_disparity,
    q_matrix,
    rgb8,
)
from ..problems import Problem
from ..schema import BINARY, INFER_RESPONSES
from ..settings import Settings

router = APIRouter(tags=["inference"], dependencies=[Depends(reject_unknown_fields)])

MEDIA = {"png16": "image/png", "npy": "application/x-npy", "npz": "application/x-npz", "color": "image/png"}

LeftFile = Annotated[UploadFile, File(description="Left image")]
RightFile = Annotated[UploadFile, File(description="Right image, same size")]
ModelField = Annotated[str | None, Form(description="Model name; the default model if omitted")]
FormatField = Annotated[Literal["png16", "npy", "npz", "color"] | None,
                        Form(description="Response format; overrides Accept (color: only by this field)")]
DepthFormatField = Annotated[Literal["png16", "npy", "npz"] | None, Form(description="Response format; overrides Accept")]
MaxSideField = Annotated[int | None, Form(ge=32, description="Downsample so the longer side is at most this; "
                                                            "the result comes back at the input resolution")]
ScaleField = Annotated[float | None, Form(gt=0, le=1, allow_inf_nan=False,
                                          description="Downsample by this factor (0 < scale <= 1)")]
MinConfidenceField = Annotated[float | None, Form(ge=0, le=1, allow_inf_nan=False,
                                                  description="Pixels whose confidence is below this are invalid "
                                                              "(0 in PNG, NaN in NPY/NPZ, left out of point clouds)")]
ColorMinField = Annotated[float | None, Form(allow_inf_nan=False, description="format=color: disparity shown "
                                                                               "darkest (default 0)")]
ColorMaxField = Annotated[float | None, Form(allow_inf_nan=False, description="format=color: disparity shown "
                                                                               "brightest (default the model's range)")]
RigField = Annotated[str | None, Form(description="A rig loaded at startup (GET /v1/rigs): the pair is raw, "
                                                  "rectified with its calibration; answers in the rectified left frame")]
CalibrationField = Annotated[str | None, Form(description="A rig's calibration, inline (JSON: image_size, left/right "
                                                          "K and D, R, T, units); as rig, without a name")]
QualityField = Annotated[Literal["fast", "balanced", "best"] | None,
                         Form(description="Quality profile (GET /v1/models lists each model's, with its measured time "
                                          "and accuracy); default DBSTEREO_DEFAULT_QUALITY, balanced")]
TimeoutHeader = Annotated[str | None, Header(alias="X-Request-Timeout-Ms",
                                             description="Shortens the request deadline (milliseconds)")]


@dataclass(frozen=True)
class Maps:
    """A result's arrays at the request's size, low-confidence pixels already invalid."""

    disparity: np.ndarray
    confidence: np.ndarray | None
    max_disparity: float


@dataclass(frozen=True)
class Encoding:
    """How one response format is written: the bytes, and the headers that say how to read them."""

    encode: Callable[[Maps], bytes]
    headers: dict[str, str]


def _npz(maps: Maps, **extra: np.ndarray) -> bytes:
    arrays = {"disparity": maps.disparity, **({"confidence": maps.confidence} if maps.confidence is not None else {})}
    return encode_npz({**arrays, **extra})


def disparity_table(color_min: float | None, color_max: float | None) -> dict[str, Encoding]:
    return {
        "png16": Encoding(lambda m: encode_disparity_png(m.disparity), {"X-Disparity-Scale": "256"}),
        "npy": Encoding(lambda m: encode_npy(m.disparity), {"X-Disparity-Unit": "pixel"}),
        "npz": Encoding(_npz, {"X-Disparity-Unit": "pixel"}),
        "color": Encoding(lambda m: encode_color_png(m.disparity, color_min if color_min is not None else 0.0,
                                                     color_max if color_max is not None else m.max_disparity),
                          {"X-Color-Map": "turbo"}),
    }


def depth_table(to_depth: Callable[[np.ndarray], np.ndarray]) -> dict[str, Encoding]:
    return {
        "png16": Encoding(lambda m: encode_depth_png(to_depth(m.disparity)),
                          {"X-Depth-Unit": "millimetre", "X-Depth-Scale": "0.001"}),
        "npy": Encoding(lambda m: encode_npy(to_depth(m.disparity)), {"X-Depth-Unit": "metre"}),
        "npz": Encoding(lambda m: _npz(m, depth=to_depth(m.disparity)), {"X-Depth-Unit": "metre"}),
    }


def maps_of(result: InferenceResult, min_confidence: float | None) -> Maps:
    return Maps(mask_low_confidence(result.disparity, result.confidence, min_confidence), result.confidence,
                float(result.model.manifest.max_disparity))


def response_headers(result: InferenceResult, encode_s: float, extra: dict[str, str]) -> dict[str, str]:
    timings = {**result.timings, "encode": encode_s, "total": time.perf_counter() - result.started}
    return {"Server-Timing": ", ".join(f"{k};dur={v * 1000:.1f}" for k, v in timings.items()),
            "X-Model-Name": result.model.name, "X-Model-Version": result.model.manifest.version,
            "X-Quality": result.quality, **extra}


T = TypeVar("T")


async def encode_on_pool(result: InferenceResult, engine: Engine, work: Callable[[], T]) -> tuple[T, float]:
    t0 = time.perf_counter()
    body = await until(result.deadline, "encoding", asyncio.get_running_loop().run_in_executor(engine.codec_pool, work))
    return body, time.perf_counter() - t0


async def serve_pair(request: Request, pair: PairRequest, fmt_field: str | None, table: dict[str, Encoding],
                     engine: Engine, settings: Settings, min_confidence: float | None = None,
                     extra_headers: dict[str, str] | None = None) -> Response:
    """Negotiate, infer, mask, convert and encode on the codec pool, attach the timing/identity headers."""
    fmt = choose_format(fmt_field, request.headers.get("accept"))
    if fmt not in table:
        raise Problem("not-acceptable", f"format {fmt!r} is not offered here; use one of {sorted(table)}")
    result = await infer_pair(request, pair, engine, settings)
    encoding = table[fmt]
    body, encode_s = await encode_on_pool(result, engine, lambda: encoding.encode(maps_of(result, min_confidence)))
    extra = {**encoding.headers, **(extra_headers or {})}
    if min_confidence is not None:
        extra["X-Min-Confidence"] = str(min_confidence)
    return Response(body, media_type=MEDIA[fmt], headers=response_headers(result, encode_s, extra))


@router.post("/v1/disparity", response_class=Response, responses=INFER_RESPONSES,
             summary="Dense disparity of a rectified pair (left view, pixels)")
async def disparity(request: Request, engine: EngineDep, settings: SettingsDep, left: LeftFile, right: RightFile,
                    model: ModelField = None, format: FormatField = None, max_side: MaxSideField = None,
                    scale: ScaleField = None, min_confidence: MinConfidenceField = None,
                    color_min: ColorMinField = None, color_max: ColorMaxField = None, rig: RigField = None,
                    calibration: CalibrationField = None, quality: QualityField = None,
                    timeout_ms: TimeoutHeader = None) -> Response:
    cal, cal_headers = await calibration_of(request, engine, rig, calibration)
    pair = PairRequest(left, right, model, max_side, scale, timeout_ms, needs_confidence=min_confidence is not None,
                       calibration=cal, quality=quality)
    return await serve_pair(request, pair, format, disparity_table(color_min, color_max), engine, settings,
                            min_confidence, extra_headers=cal_headers)


async def calibration_of(request: Request, engine: Engine, rig: str | None, calibration: str | None):
    """(calibration or None, the headers that name it), refused before any work if unusable.
    The form's own values: FastAPI reads an empty field as an absent one, and an empty
    ``calibration=`` would then answer a raw pair as if it were rectified."""
    form = await request.form()  # parsed already for the route's fields: no second read
    raw_rig, raw_cal = form.get("rig"), form.get("calibration")
    rig = raw_rig if isinstance(raw_rig, str) else rig
    calibration = raw_cal if isinstance(raw_cal, str) else calibration
    found = engine.rigs.resolve(rig, calibration)
    return (None, {}) if found is None else found


async def rectification_of(engine: Engine, cal) -> Rectification:
    """The calibration's rectification (maps cached; made on the codec pool on first use)."""
    return await asyncio.get_running_loop().run_in_executor(engine.codec_pool, engine.rigs.cache.get, cal)


FxField = Annotated[float | None, Form(gt=0, allow_inf_nan=False, description="Focal length in pixels (at the input size)")]
BaselineField = Annotated[float | None, Form(gt=0, allow_inf_nan=False, description="Baseline in metres")]
DoffsField = Annotated[float, Form(allow_inf_nan=False, description="x-difference of principal points (px)")]


@router.post("/v1/depth", response_class=Response, responses=INFER_RESPONSES,
             summary="Metric depth of a rectified pair: Z = fx * baseline / (d + doffs)")
async def depth(request: Request, engine: EngineDep, settings: SettingsDep, left: LeftFile, right: RightFile,
                fx: FxField = None, baseline: BaselineField = None, doffs: DoffsField = 0.0,
                model: ModelField = None, format: DepthFormatField = None, max_side: MaxSideField = None,
                scale: ScaleField = None, min_confidence: MinConfidenceField = None, rig: RigField = None,
                calibration: CalibrationField = None, quality: QualityField = None,
                timeout_ms: TimeoutHeader = None) -> Response:
    cal, cal_headers = await calibration_of(request, engine, rig, calibration)
    if cal is not None:
        if fx is not None or baseline is not None:
            raise Problem("invalid-parameter", "with a rig or calibration, fx and baseline come from its rectified "
                                               "camera: leave them out")
        rect = await rectification_of(engine, cal)
        fx, baseline, doffs = rect.focal_px, rect.baseline_m, 0.0
    elif fx is None or baseline is None:
        missing = [n for n, v in (("fx", fx), ("baseline", baseline)) if v is None]
        raise Problem("missing-field", f"give fx and baseline, or a rig or calibration (missing: {', '.join(missing)})")
    check_depth_parameters(fx, baseline, doffs, settings.min_depth_disparity)
    pair = PairRequest(left, right, model, max_side, scale, timeout_ms, needs_confidence=min_confidence is not None,
                       calibration=cal, quality=quality)
    min_disp = settings.min_depth_disparity
    f, b, o = fx, baseline, doffs
    table = depth_table(lambda d: depth_from_disparity(d, f, b, o, min_disp))
    return await serve_pair(request, pair, format, table, engine, settings, min_confidence,
                            extra_headers={"X-Min-Disparity": str(min_disp), **cal_headers})


def parse_q(text: str) -> np.ndarray:
    """OpenCV's 4x4 Q (stereoRectify) as 16 numbers, row-major, separated by commas or spaces."""
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise Problem("invalid-parameter", "Q must be 16 numbers separated by commas or spaces") from None
    if len(values) != 16 or not all(math.isfinite(v) for v in values):
        raise Problem("invalid-parameter", f"Q must be 16 finite numbers; got {len(values)}")
    return np.array(values).reshape(4, 4)


PLY_RESPONSES = {**INFER_RESPONSES, 200: {"content": {"application/x-ply": BINARY},
                                          "description": "Binary little-endian PLY: float x, y, z in metres, "
                                                         "uchar red, green, blue from the left image",
                                          "headers": {**INFER_RESPONSES[200]["headers"],
                                                      "X-Point-Count": {"schema": {"type": "integer"}}}}}


@router.post("/v1/pointcloud", response_class=Response, responses=PLY_RESPONSES,
             summary="3D points of a rectified pair (binary PLY, metres, left camera frame)")
async def pointcloud(request: Request, engine: EngineDep, settings: SettingsDep, left: LeftFile, right: RightFile,
                     fx: Annotated[float | None, Form(gt=0, allow_inf_nan=False,
                                                      description="Focal length x (px); with cx, cy, baseline, "
                                                                  "or give Q")] = None,
                     fy: Annotated[float | None, Form(gt=0, allow_inf_nan=False,
                                                      description="Focal length y (px); default fx")] = None,
                     cx: Annotated[float | None, Form(allow_inf_nan=False, description="Principal point x (px)")] = None,
                     cy: Annotated[float | None, Form(allow_inf_nan=False, description="Principal point y (px)")] = None,
                     baseline: Annotated[float | None, Form(gt=0, allow_inf_nan=False,
                                                            description="Baseline in metres")] = None,
                     doffs: DoffsField = 0.0,
                     Q: Annotated[str | None, Form(description="OpenCV's 4x4 reprojection matrix, 16 numbers "
                                                               "row-major; replaces fx, fy, cx, cy, baseline")] = None,
                     stride: Annotated[int, Form(ge=1, le=64, description="Keep every stride-th row and column")] = 1,
                     model: ModelField = None, max_side: MaxSideField = None, scale: ScaleField = None,
                     min_confidence: MinConfidenceField = None, rig: RigField = None,
                     calibration: CalibrationField = None, quality: QualityField = None,
                     timeout_ms: TimeoutHeader = None) -> Response:
    choose_format(None, request.headers.get("accept"), PLY, "ply")  # 406 before any work if PLY is not acceptable
    cal, cal_headers = await calibration_of(request, engine, rig, calibration)
    if cal is not None:
        if Q is not None or any(v is not None for v in (fx, fy, cx, cy, baseline)):
            raise Problem("invalid-parameter", "with a rig or calibration, Q comes from its rectified cameras: "
                                               "leave out Q, fx, fy, cx, cy and baseline")
        q = (await rectification_of(engine, cal)).q_metres
    elif Q is not None:
        q = parse_q(Q)
    else:
        missing = [n for n, v in (("fx", fx), ("cx", cx), ("cy", cy), ("baseline", baseline)) if v is None]
        if missing:
            raise Problem("missing-field", f"give Q, or fx, cx, cy and baseline (missing: {', '.join(missing)})")
        assert fx is not None and cx is not None and cy is not None and baseline is not None
        q = q_matrix(fx, fy or fx, cx, cy, baseline, doffs)
    limit = settings.max_work_pixels

    def check_points(size: tuple[int, int]) -> None:
        check_reprojection(q, size, settings.min_depth_disparity)
        n = -(-size[0] // stride) * -(-size[1] // stride)
        if n > limit:
            need = math.ceil(math.sqrt(size[0] * size[1] / limit))
            raise Problem("invalid-parameter", f"{size[1]}x{size[0]} at stride {stride} is {n} points; the limit is "
                                               f"{limit} (DBSTEREO_MAX_WORK_PIXELS): use stride >= {need}")

    pair = PairRequest(left, right, model, max_side, scale, timeout_ms, needs_confidence=min_confidence is not None,
                       check_size=check_points, keep_left=True, calibration=cal, quality=quality)
    result = await infer_pair(request, pair, engine, settings)
    left_image = result.left_image
    assert left_image is not None  # kept by keep_left=True

    def encode() -> tuple[bytes, int]:
        maps = maps_of(result, min_confidence)
        pts, where = points_from_disparity(maps.disparity, q=q, min_disparity=settings.min_depth_disparity,
                                           stride=stride)
        colors = rgb8(left_image)[where[:, 0], where[:, 1]]
        return encode_ply(pts, colors), len(pts)

    (body, count), encode_s = await encode_on_pool(result, engine, encode)
    extra = {"X-Point-Count": str(count), "X-Min-Disparity": str(settings.min_depth_disparity), **cal_headers}
    if min_confidence is not None:
        extra["X-Min-Confidence"] = str(min_confidence)
    return Response(body, media_type="application/x-ply", headers=response_headers(result, encode_s, extra))
