"""GET /: a small page for people evaluating the service (upload a pair or take the bundled sample,
see disparity, confidence and the Server-Timing breakdown), and the few static files it uses.
Everything is served from the package: the page works offline, like /docs."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from ..problems import Problem

router = APIRouter(tags=["page"])

STATIC = Path(__file__).resolve().parent.parent / "static"
# Only these files, by name: no path from the URL ever reaches the filesystem.
FILES = {"sample-left.png": "image/png", "sample-right.png": "image/png"}


@router.get("/", response_class=FileResponse, summary="The evaluation page",
            responses={200: {"content": {"text/html": {}}, "description": "HTML page"}})
async def page() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html; charset=utf-8")


@router.get("/static/{name}", response_class=FileResponse, summary="The page's sample pair",
            responses={200: {"content": {"image/png": {}}, "description": "PNG"}, 404: {"description": "not-found"}})
async def static(name: str) -> FileResponse:
    if name not in FILES:
        raise Problem("not-found", f"no static file {name!r}")
    return FileResponse(STATIC / name, media_type=FILES[name], headers={"Cache-Control": "public, max-age=3600"})
