"""RFC 9457 problem details. Every error the service returns is one of these stable types."""

from __future__ import annotations

from fastapi import Request
from fastapi.responses import JSONResponse

PROBLEM_MEDIA_TYPE = "application/problem+json"

# slug -> (status, title). The type URI is "/problems/<slug>"; GET it for the description.
PROBLEMS: dict[str, tuple[int, str]] = {
    "bad-request": (400, "Malformed HTTP request"),
    "invalid-image": (400, "The image could not be decoded"),
    "invalid-frame": (400, "The stream message is not a frame (header length, JSON header, images)"),
    "unauthorized": (401, "A valid API key is needed"),
    "forbidden": (403, "This API key may not use this route"),
    "not-found": (404, "No such resource"),
    "unknown-model": (404, "No such model"),
    "unknown-rig": (404, "No such camera rig"),
    "method-not-allowed": (405, "Method not allowed"),
    "not-acceptable": (406, "No acceptable response format"),
    "request-timeout": (408, "The request did not arrive in time"),
    "payload-too-large": (413, "Request body too large"),
    "image-too-large": (413, "Image has too many pixels"),
    "unsupported-media-type": (415, "Unsupported media type"),
    "missing-field": (422, "A required field is missing"),
    "invalid-parameter": (422, "A parameter is invalid"),
    "unknown-field": (422, "The request has a field or query parameter the route does not take"),
    "shape-mismatch": (422, "Left and right images differ in size"),
    "image-too-small": (422, "Image is smaller than the model can match"),
    "invalid-calibration": (422, "The calibration cannot be read or used"),
    "calibration-mismatch": (422, "The images are not the size the calibration is for"),
    "confidence-unavailable": (422, "The model has no confidence output"),
    "quality-unavailable": (422, "The model does not offer this quality profile"),
    "too-many-requests": (429, "This API key is over its limit"),
    "internal-error": (500, "Internal error"),
    "not-ready": (503, "Service not ready"),
    "queue-full": (503, "Too many queued requests"),
    "deadline-exceeded": (504, "Request deadline exceeded"),
}


def problem_type(slug: str) -> str:
    return f"/problems/{slug}"


class Problem(Exception):
    def __init__(self, slug: str, detail: str, headers: dict[str, str] | None = None, **extra) -> None:
        if slug not in PROBLEMS:
            raise KeyError(slug)
        super().__init__(detail)
        self.slug, self.detail, self.headers, self.extra = slug, detail, headers or {}, extra

    @property
    def status(self) -> int:
        return PROBLEMS[self.slug][0]


def problem_response(slug: str, detail: str, instance: str | None = None, headers: dict | None = None,
                     **extra) -> JSONResponse:
    status, title = PROBLEMS[slug]
    body = {"type": problem_type(slug), "title": title, "status": status, "detail": detail}
    if instance:
        body["instance"] = instance
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_MEDIA_TYPE)


async def problem_handler(request: Request, exc: Problem) -> JSONResponse:
    """The response for a raised Problem. It records the type on the request so that the guard,
    the one place that counts rejections, counts it once (the guard also adds X-Request-ID)."""
    request.state.problem = exc.slug
    return problem_response(exc.slug, exc.detail, instance=request.url.path, headers=dict(exc.headers), **exc.extra)


def errors_table() -> str:
    """The docs' errors table, generated from PROBLEMS: one source of truth."""
    rows = ["| type | status | meaning |", "| --- | --- | --- |"]
    rows += [f"| `{problem_type(slug)}` | {status} | {title} |" for slug, (status, title) in PROBLEMS.items()]
    return "\n".join(rows)


if __name__ == "__main__":
    print(errors_table())
