"""Liveness and readiness, ours and the Open Inference Protocol's; HEAD too (load balancers
and Docker health checks probe with it), kept out of the schema (one operation per route)."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import EngineDep
from ..problems import problem_response
from ..schema import PROBLEM

router = APIRouter()


@router.get("/healthz", tags=["health"], summary="Liveness: the process and its event loop answer")
async def healthz() -> dict:
    return {"status": "alive"}


@router.get("/readyz", tags=["health"], summary="Readiness: default model loaded and warm, not draining",
            responses={503: PROBLEM})
async def readyz(engine: EngineDep):
    if engine.ready:
        return {"status": "ready", "models": sorted(n for n, m in engine.models.items() if m.warmed)}
    return problem_response("not-ready", engine.not_ready_reason(), instance="/readyz")


@router.get("/v2/health/live", tags=["open-inference-protocol"])
async def oip_live() -> dict:
    return {"live": True}


@router.get("/v2/health/ready", tags=["open-inference-protocol"], responses={503: PROBLEM})
async def oip_ready(engine: EngineDep):
    if engine.ready:
        return {"ready": True}
    return problem_response("not-ready", engine.not_ready_reason(), instance="/v2/health/ready")


for _path, _probe in (("/healthz", healthz), ("/readyz", readyz), ("/v2/health/live", oip_live),
                      ("/v2/health/ready", oip_ready)):
    router.add_api_route(_path, _probe, methods=["HEAD"], include_in_schema=False)
