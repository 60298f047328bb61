"""Swagger UI from the ``swagger-ui-bundle`` wheel, so ``/docs`` renders on an air-gapped robot
network: FastAPI's default page loads its JavaScript and CSS from a public CDN."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse
from swagger_ui_bundle import swagger_ui_path

from ..problems import Problem

ASSET_PREFIX = "/docs/assets/"
# The only files the page needs; nothing else of the bundle's folder is reachable.
ASSETS = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css", "favicon-32x32.png": "image/png"}

router = APIRouter(include_in_schema=False)


@router.get("/docs")
async def swagger_page() -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url="/openapi.json", title="dbstereo-service API",
        swagger_js_url=ASSET_PREFIX + "swagger-ui-bundle.js", swagger_css_url=ASSET_PREFIX + "swagger-ui.css",
        swagger_favicon_url=ASSET_PREFIX + "favicon-32x32.png",
    )


@router.get(ASSET_PREFIX + "{name}")
async def swagger_asset(name: str) -> FileResponse:
    if name not in ASSETS:
        raise Problem("not-found", f"no docs asset {name!r}")
    return FileResponse(Path(str(swagger_ui_path)) / name, media_type=ASSETS[name],
                        headers={"Cache-Control": "public, max-age=86400"})
