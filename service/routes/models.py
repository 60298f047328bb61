"""The models being served: our catalogue (/v1/models) and the Open Inference Protocol's
model metadata and readiness (/v2/models/{name}[/ready])."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import EngineDep, SettingsDep
from ..engine import Engine
from ..model_store import LoadedModel
from ..problems import Problem, problem_response
from ..schema import PROBLEM

catalog = APIRouter()
oip = APIRouter(tags=["open-inference-protocol"])


@catalog.get("/v1/models", tags=["models"], summary="Loaded models, their providers and model cards")
async def list_models(engine: EngineDep, settings: SettingsDep) -> dict:
    return {"default": settings.default_model, "default_quality": settings.default_quality,
            "models": [m.describe() for m in engine.models.values()],
            "unavailable": engine.failures}


def model_or_404(engine: Engine, name: str) -> LoadedModel:
    m = engine.models.get(name)
    if m is None:
        raise Problem("unknown-model", f"no model {name!r}; available: {sorted(engine.models)}")
    return m


@oip.get("/v2/models/{name}", responses={404: PROBLEM})
async def oip_model(name: str, engine: EngineDep) -> dict:
    m = model_or_404(engine, name)
    man = m.manifest
    return {
        "name": man.name, "versions": [man.version], "platform": "onnxruntime_onnx",
        # The contract of POST /v2/models/{name}/infer (RGB bytes in, maps out), not the ONNX graph's.
        "inputs": [{"name": i["name"], "datatype": "UINT8", "shape": [-1, -1, 3]} for i in man.inputs],
        "outputs": [{"name": n, "datatype": "FP32", "shape": [-1, -1]} for n in man.output_names],
        "parameters": {"providers": m.providers_active, "providers_requested": m.providers_requested,
                       "provider_fallback": m.fallback, "divisor": man.divisor,
                       "max_disparity": man.max_disparity, "variant": man.variant},
    }


@oip.get("/v2/models/{name}/ready", responses={404: PROBLEM, 503: PROBLEM})
async def oip_model_ready(name: str, engine: EngineDep):
    m = model_or_404(engine, name)
    if m.warmed and not engine.draining:
        return {"name": name, "ready": True}
    return problem_response("not-ready", engine.not_ready_reason(), instance=f"/v2/models/{name}/ready")
