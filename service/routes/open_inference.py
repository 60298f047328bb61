"""POST /v2/models/{name}/infer: the Open Inference Protocol's inference (KServe v2, Triton), JSON
or binary tensors (oip.py), through the same admission, batching and deadline as /v1. Errors keep
the protocol's shape, {"error": "..."}, with the status our problem type has."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

from fastapi import APIRouter, Header, Request
from fastapi.responses import JSONResponse, Response

from ..deps import EngineDep, SettingsDep
from ..inference import infer_arrays, resolve_model, resolve_quality
from ..oip import HEADER_LENGTH, ProtocolError, TooLarge, parse_request, write_response
from ..problems import Problem
from .inference import response_headers

router = APIRouter(tags=["open-inference-protocol"])

TENSOR = {"type": "object", "required": ["name", "shape", "datatype"],
          "properties": {"name": {"type": "string", "enum": ["left", "right"]},
                         "shape": {"type": "array", "items": {"type": "integer"}},
                         "datatype": {"type": "string", "enum": ["UINT8"]},
                         "data": {"type": "array"},
                         "parameters": {"type": "object",
                                        "properties": {"binary_data_size": {"type": "integer"}}}}}
REQUEST_BODY = {
    "required": True,
    "description": "Inputs 'left' and 'right', UINT8, shape [H, W, 3] (RGB) or [H, W]. JSON, or with "
                   "Inference-Header-Content-Length: that many bytes of JSON followed by the binary tensors.",
    "content": {
        "application/json": {"schema": {
            "type": "object", "required": ["inputs"],
            "properties": {"id": {"type": "string"},
                           "inputs": {"type": "array", "items": TENSOR, "minItems": 2, "maxItems": 2},
                           "outputs": {"type": "array", "items": {"type": "object", "properties": {
                               "name": {"type": "string", "enum": ["disparity", "confidence"]},
                               "parameters": {"type": "object",
                                              "properties": {"binary_data": {"type": "boolean"}}}}}},
                           "parameters": {"type": "object",
                                          "properties": {"binary_data_output": {"type": "boolean"},
                                                         "quality": {"type": "string",
                                                                     "enum": ["fast", "balanced", "best"]}}}}}},
        "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
    },
}
ERROR = {"content": {"application/json": {"schema": {"type": "object", "required": ["error"],
                                                       "properties": {"error": {"type": "string"}}}}}}
RESPONSES: dict = {
    200: {"description": "Outputs 'disparity' (pixels) and 'confidence' ([0, 1]), FP32 [H, W]; binary ones "
                         "follow the JSON header (Inference-Header-Content-Length)",
          "content": {"application/json": {"schema": {"type": "object"}},
                      "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}},
    **{s: {**ERROR, "description": d} for s, d in ((400, "bad request"), (404, "unknown model"),
                                                    (413, "too large"), (503, "not ready / queue full"),
                                                    (504, "deadline exceeded"))},
}


def error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status, headers=headers)


@router.post("/v2/models/{name}/infer", responses=RESPONSES, openapi_extra={"requestBody": REQUEST_BODY},
             summary="Open Inference Protocol inference (JSON or binary tensors)")
async def oip_infer(name: str, request: Request, engine: EngineDep, settings: SettingsDep,
                    timeout_ms: Annotated[str | None, Header(alias="X-Request-Timeout-Ms")] = None) -> Response:
    try:
        model = resolve_model(engine, settings, name, needs_confidence=False)
        # The guard has already bounded the body (cap, budget, timeout); parsing it, and below
        # writing the answer, are CPU work of up to the cap's size: on the codec pool, not the loop.
        body = await request.body()
        loop = asyncio.get_running_loop()
        req = await loop.run_in_executor(engine.codec_pool, lambda: parse_request(
            body, request.headers.get(HEADER_LENGTH), model.manifest.output_names,
            max_pixels=settings.max_pixels, max_side=settings.max_side_limit,
            max_json_values=settings.max_json_output_values, max_json_bytes=settings.max_oip_json_bytes))
        quality = resolve_quality(model, settings, req.quality)
        found = engine.rigs.resolve(None, req.calibration)
        cal, cal_headers = found if found is not None else (None, {})
        result = await infer_arrays(request, req.left, req.right, model, engine, settings, timeout_ms, calibration=cal,
                                    quality=quality)
    except TooLarge as e:
        request.state.problem = "payload-too-large"
        return error(413, str(e))
    except ProtocolError as e:
        request.state.problem = "invalid-parameter"
        return error(400, str(e))
    except Problem as p:
        request.state.problem = p.slug
        return error(p.status, p.detail, dict(p.headers))
    t0 = time.perf_counter()
    tensors = {"disparity": result.disparity}
    if result.confidence is not None:
        tensors["confidence"] = result.confidence
    content, headers, media = await asyncio.get_running_loop().run_in_executor(
        engine.codec_pool, lambda: write_response(req, result.model.name, result.model.manifest.version, tensors,
                                                  result.quality))
    return Response(content, media_type=media,
                    headers={**headers, **response_headers(result, time.perf_counter() - t0, cal_headers)})
