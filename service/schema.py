"""OpenAPI fragments shared by the route modules."""

from __future__ import annotations

from typing import Any

from .problems import PROBLEM_MEDIA_TYPE

BINARY = {"schema": {"type": "string", "format": "binary"}}
PROBLEM = {"content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
INFER_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/png": BINARY, "application/x-npy": BINARY, "application/x-npz": BINARY},
          "description": "png16: uint16, value = disparity x 256 (KITTI), 0 = invalid. npy: float32 H x W pixels, "
                         "NaN = invalid. npz: float32 arrays disparity, confidence (where the model has it) and, "
                         "on /v1/depth, depth. color: 8-bit RGB PNG, turbo colour map, black = invalid.",
          "headers": {"Server-Timing": {"schema": {"type": "string"}},
                      "X-Request-ID": {"schema": {"type": "string"}},
                      "X-Model-Name": {"schema": {"type": "string"}},
                      "X-Model-Version": {"schema": {"type": "string"}},
                      "X-Quality": {"schema": {"type": "string", "enum": ["fast", "balanced", "best"]}}}},
    **{status: {**PROBLEM, "description": title} for status, title in
       ((400, "invalid-image"), (404, "unknown-model"), (406, "not-acceptable"),
        (413, "payload-too-large / image-too-large"), (415, "unsupported-media-type"),
        (422, "missing-field / invalid-parameter / unknown-field / shape-mismatch / confidence-unavailable / "
              "quality-unavailable"),
        (503, "not-ready / queue-full"),
        (504, "deadline-exceeded"))},
}
