"""About the service itself: Prometheus metrics and the problem-type documents."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..deps import MetricsDep
from ..problems import PROBLEMS, Problem, problem_type
from ..schema import PROBLEM

router = APIRouter()


@router.get("/metrics", tags=["health"], summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}})
async def prometheus(metrics: MetricsDep) -> Response:
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/problems/{slug}", tags=["errors"], summary="What a problem type means", responses={404: PROBLEM})
async def problem_doc(slug: str) -> dict:
    if slug not in PROBLEMS:
        raise Problem("not-found", f"no problem type {slug!r}")
    status, title = PROBLEMS[slug]
    return {"type": problem_type(slug), "status": status, "title": title}
