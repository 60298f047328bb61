"""POST /v1/disparity and /v1/depth: parse the form, run the pair (inference.py), encode the
answer with the format's entry of an encoder table, attach timing and identity headers."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, File, Form, Header, Request, UploadFile
from fastapi.responses import Response

from ..codecs import depth_from_disparity, encode_depth_png, encode_disparity_png, encode_npy
from ..deps import EngineDep, SettingsDep
from ..engine import Engine
from ..inference import PairRequest, infer_pair, until
from ..negotiation import choose_format
from ..problems import Problem
from ..schema import INFER_RESPONSES
from ..settings import Settings

router = APIRouter(tags=["inference"])

MEDIA = {"png16": "image/png", "npy": "application/x-npy"}

LeftFile = Annotated[UploadFile, File(description="Left image")]
RightFile = Annotated[UploadFile, File(description="Right image, same size")]
ModelField = Annotated[str | None, Form(description="Model name; the default model if omitted")]
FormatField = Annotated[Literal["png16", "npy"] | None, Form(description="Response format; overrides Accept")]
MaxSideField = Annotated[int | None, Form(ge=32, description="Downsample so the longer side is at most this; "
                                                            "the result comes back at the input resolution")]
ScaleField = Annotated[float | None, Form(gt=0, le=1, allow_inf_nan=False,
                                          description="Downsample by this factor (0 < scale <= 1)")]
TimeoutHeader = Annotated[str | None, Header(alias="X-Request-Timeout-Ms",
                                             description="Shortens the request deadline (milliseconds)")]


@dataclass(frozen=True)
class Encoding:
    """How one response format is written: the bytes, and the headers that say how to read them."""

    encode: Callable[[np.ndarray], bytes]
    headers: dict[str, str]


DISPARITY = {"png16": Encoding(encode_disparity_png, {"X-Disparity-Scale": "256"}),
             "npy": Encoding(encode_npy, {"X-Disparity-Unit": "pixel"})}
DEPTH = {"png16": Encoding(encode_depth_png, {"X-Depth-Unit": "millimetre", "X-Depth-Scale": "0.001"}),
         "npy": Encoding(encode_npy, {"X-Depth-Unit": "metre"})}


async def serve_pair(request: Request, pair: PairRequest, fmt_field: str | None, table: dict[str, Encoding],
                     engine: Engine, settings: Settings, to_output: Callable[[np.ndarray], np.ndarray] | None = None,
                     extra_headers: dict[str, str] | None = None) -> Response:
    """Negotiate, infer, convert and encode on the codec pool, attach the timing/identity headers."""
    fmt = choose_format(fmt_field, request.headers.get("accept"))
    result = await infer_pair(request, pair, engine, settings)
    encoding = table[fmt]

    def encode() -> bytes:
        out = to_output(result.disparity) if to_output else result.disparity
        return encoding.encode(out)

    t0 = time.perf_counter()
    body = await until(result.deadline, "encoding", asyncio.get_running_loop().run_in_executor(engine.codec_pool,
                                                                                               encode))
    timings = {**result.timings, "encode": time.perf_counter() - t0, "total": time.perf_counter() - result.started}
    headers = {"Server-Timing": ", ".join(f"{k};dur={v * 1000:.1f}" for k, v in timings.items()),
               "X-Model-Name": result.model.name, "X-Model-Version": result.model.manifest.version,
               **encoding.headers, **(extra_headers or {})}
    return Response(body, media_type=MEDIA[fmt], headers=headers)


@router.post("/v1/disparity", response_class=Response, responses=INFER_RESPONSES,
             summary="Dense disparity of a rectified pair (left view, pixels)")
async def disparity(request: Request, engine: EngineDep, settings: SettingsDep, left: LeftFile, right: RightFile,
                    model: ModelField = None, format: FormatField = None, max_side: MaxSideField = None,
                    scale: ScaleField = None, timeout_ms: TimeoutHeader = None) -> Response:
    pair = PairRequest(left, right, model, max_side, scale, timeout_ms)
    return await serve_pair(request, pair, format, DISPARITY, engine, settings)


@router.post("/v1/depth", response_class=Response, responses=INFER_RESPONSES,
             summary="Metric depth of a rectified pair: Z = fx * baseline / (d + doffs)")
async def depth(request: Request, engine: EngineDep, settings: SettingsDep, left: LeftFile, right: RightFile,
                fx: Annotated[float, Form(gt=0, allow_inf_nan=False,
                                          description="Focal length in pixels (at the input size)")],
                baseline: Annotated[float, Form(gt=0, allow_inf_nan=False, description="Baseline in metres")],
                doffs: Annotated[float, Form(allow_inf_nan=False,
                                             description="x-difference of principal points (px)")] = 0.0,
                model: ModelField = None, format: FormatField = None, max_side: MaxSideField = None,
                scale: ScaleField = None, timeout_ms: TimeoutHeader = None) -> Response:
    if not math.isfinite(fx * baseline):
        raise Problem("invalid-parameter", f"fx * baseline = {fx!r} * {baseline!r} is not a finite number")
    pair = PairRequest(left, right, model, max_side, scale, timeout_ms)
    min_disp = settings.min_depth_disparity
    return await serve_pair(request, pair, format, DEPTH, engine, settings,
                            to_output=lambda d: depth_from_disparity(d, fx, baseline, doffs, min_disp),
                            extra_headers={"X-Min-Disparity": str(min_disp)})
