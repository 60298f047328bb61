"""The Open Inference Protocol's (KServe v2, Triton) inference request and response, with the
binary tensor data extension: parsing into numpy arrays and writing answers. No routing here.

A request is JSON, or, with an ``Inference-Header-Content-Length: N`` header, N bytes of JSON
followed by the raw tensors of the inputs that declare ``parameters.binary_data_size``, in input
order. The answer mirrors it: outputs asked for with ``binary_data`` (or every output with
``binary_data_output``) come as raw little-endian bytes after the JSON header.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from dbstereo.calibration import check_depth
from dbstereo.runtime.profiles import QUALITIES

INPUTS = ("left", "right")
HEADER_LENGTH = "inference-header-content-length"
# Limits of the JSON reader: digits in one number (a pixel needs 3; Python's int() of thousands
# of digits is quadratic and raises past 4300), and the nesting the C parser may recurse into.
MAX_NUMBER_CHARS = 40
MAX_DEPTH = 64
# Values per json.dumps call when an answer is written as JSON text: each call holds the GIL
# (tens of milliseconds per chunk), and between chunks the event loop gets it back.
JSON_CHUNK = 1 << 16


class ProtocolError(ValueError):
    """A request the protocol (or our model's contract) does not allow: 400 {"error": ...}."""


@dataclass
class InferRequest:
    id: str | None
    left: np.ndarray  # (H, W) or (H, W, 3) uint8
    right: np.ndarray
    outputs: list[str]  # names, in the order asked
    binary: dict[str, bool] = field(default_factory=dict)  # output name -> raw bytes in the answer
    # parameters.calibration: a rig's calibration (the /v1 field's JSON, as text or an object): the
    # raw pair is rectified first, as with /v1's ``calibration``.
    calibration: str | None = None
    # parameters.quality: the profile, as /v1's ``quality`` (runtime/profiles.py); None: the default.
    quality: str | None = None


class TooLarge(ProtocolError):
    """A JSON part over the configured size: 413."""


def _json(body: bytes, header_length: str | None, max_json_bytes: int) -> tuple[dict, bytes]:
    if header_length is None:
        head, rest = body, b""
    else:
        try:
            n = int(header_length)
        except ValueError:
            raise ProtocolError(f"Inference-Header-Content-Length {header_length!r} is not an integer") from None
        if not 0 < n <= len(body):
            raise ProtocolError(f"Inference-Header-Content-Length {n} is outside the body's {len(body)} bytes")
        head, rest = body[:n], body[n:]
    if len(head) > max_json_bytes:
        # json.loads is one C call that holds the GIL: a 41 MB header stalled every other
        # request for a second. Larger tensors go in the binary part.
        raise TooLarge(f"the JSON part is {len(head)} bytes; at most {max_json_bytes} "
                       "(DBSTEREO_MAX_OIP_JSON_BYTES): send the tensors as binary data")
    try:
        doc = json.loads(head, parse_int=_bounded(int), parse_float=_bounded(float))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ProtocolError(f"the inference header is not JSON: {e}") from None
    except RecursionError:
        raise ProtocolError(f"the inference header nests deeper than {MAX_DEPTH} levels") from None
    if not isinstance(doc, dict):
        raise ProtocolError("the inference header must be a JSON object")
    if _depth(doc) > MAX_DEPTH:
        raise ProtocolError(f"the inference header nests deeper than {MAX_DEPTH} levels")
    return doc, rest


def _bounded(kind):
    def parse(text: str):
        if len(text) > MAX_NUMBER_CHARS:
            raise ProtocolError(f"a number of {len(text)} characters in the inference header "
                                f"(at most {MAX_NUMBER_CHARS})")
        return kind(text)

    return parse


def _depth(doc) -> int:
    """Nesting depth of parsed JSON, without recursion; a flat list of numbers is one level."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        if d > MAX_DEPTH:
            break
        children = node.values() if isinstance(node, dict) else node
        if isinstance(node, list) and not ({dict, list} & set(map(type, node))):
            continue  # a list of scalars (pixel data): one C-speed pass, no per-item Python work
        stack.extend((c, d + 1) for c in children if isinstance(c, (dict, list)))
    return deepest


def _object(value, what: str) -> dict:
    """An optional JSON object (``parameters``): absent is empty, anything but an object is refused."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ProtocolError(f"{what} must be an object")
    return value


def _flag(params: dict, key: str, default: bool, what: str) -> bool:
    value = params.get(key, default)
    if not isinstance(value, bool):
        raise ProtocolError(f"{what}.{key} must be true or false, not {json.dumps(value)[:40]}")
    return value


def _pixels(name: str, data) -> np.ndarray:
    """JSON ``data`` -> flat uint8: integers 0..255 exactly (no floats, booleans or strings),
    flat or nested row-major."""
    if not isinstance(data, list):
        raise ProtocolError(f"input {name!r}: 'data' must be a list of integers")
    try:
        values = np.asarray(data, dtype=object).reshape(-1)
    except ValueError:
        raise ProtocolError(f"input {name!r}: 'data' is ragged") from None
    kinds = set(map(type, values))
    if kinds - {int}:
        bad = sorted(k.__name__ for k in kinds - {int})
        raise ProtocolError(f"input {name!r}: 'data' must be integers 0..255; it holds {', '.join(bad)}")
    try:
        flat = values.astype(np.int64)
    except OverflowError:
        raise ProtocolError(f"input {name!r}: UINT8 values must lie in 0..255") from None
    if flat.size and (flat.min() < 0 or flat.max() > 255):
        raise ProtocolError(f"input {name!r}: UINT8 values must lie in 0..255")
    return flat.astype(np.uint8)


def _shape(spec: dict, max_pixels: int, max_side: int) -> tuple[int, ...]:
    name = spec.get("name")
    shape = spec.get("shape")
    if not (isinstance(shape, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in shape)):
        raise ProtocolError(f"input {name!r}: shape must be a list of integers")
    if not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 3)):
        raise ProtocolError(f"input {name!r}: shape must be [H, W, 3] (RGB) or [H, W]; got {shape}")
    h, w = shape[0], shape[1]
    if h <= 0 or w <= 0:
        raise ProtocolError(f"input {name!r}: shape {shape} has an empty side")
    if h * w > max_pixels or max(h, w) > max_side:
        raise ProtocolError(f"input {name!r}: {w}x{h} = {w * h} pixels; the limit is {max_pixels} pixels "
                            f"and {max_side} per side")
    if spec.get("datatype") != "UINT8":
        raise ProtocolError(f"input {name!r}: datatype must be UINT8; got {spec.get('datatype')!r}")
    return tuple(shape)


def parse_request(body: bytes, header_length: str | None, available_outputs: list[str], *, max_pixels: int,
                  max_side: int, max_json_values: int = 1 << 62, max_json_bytes: int = 1 << 62) -> InferRequest:
    """Validate shapes and sizes from the JSON first (limits before any array is built), then read
    the tensors from the JSON ``data`` or the binary part."""
    doc, rest = _json(body, header_length, max_json_bytes)
    inputs = doc.get("inputs")
    if not isinstance(inputs, list) or not all(isinstance(i, dict) for i in inputs):
        raise ProtocolError("'inputs' must be a list of tensor objects")
    names = [i.get("name") for i in inputs]
    if sorted(n for n in names if isinstance(n, str)) != sorted(INPUTS) or len(names) != 2:
        raise ProtocolError(f"inputs must be exactly 'left' and 'right'; got {names}")
    shapes = {i["name"]: _shape(i, max_pixels, max_side) for i in inputs}
    if shapes["left"] != shapes["right"]:
        raise ProtocolError(f"left has shape {list(shapes['left'])}, right {list(shapes['right'])}")
    arrays: dict[str, np.ndarray] = {}
    offset = 0
    for spec in inputs:
        name, shape = spec["name"], shapes[spec["name"]]
        count = math.prod(shape)
        params = _object(spec.get("parameters"), f"input {name!r}: parameters")
        size = params.get("binary_data_size")
        if size is not None:
            if not isinstance(size, int) or isinstance(size, bool) or size != count:
                raise ProtocolError(f"input {name!r}: binary_data_size {size} is not {count} (the shape's UINT8 count)")
            if offset + count > len(rest):
                raise ProtocolError(f"input {name!r}: the body holds {len(rest) - offset} binary bytes, "
                                    f"{count} needed")
            arrays[name] = np.frombuffer(rest, np.uint8, count, offset).reshape(shape)
            offset += count
        else:
            data = spec.get("data")
            if data is None:
                raise ProtocolError(f"input {name!r} has neither 'data' nor parameters.binary_data_size")
            if isinstance(data, list) and len(data) not in (count, shape[0]):
                raise ProtocolError(f"input {name!r}: {len(data)} values for shape {list(shape)} ({count})")
            flat = _pixels(name, data)
            if flat.size != count:
                raise ProtocolError(f"input {name!r}: {flat.size} values for shape {list(shape)} ({count})")
            arrays[name] = flat.reshape(shape)
    if offset != len(rest):
        raise ProtocolError(f"{len(rest) - offset} binary bytes after the last declared tensor")

    params = _object(doc.get("parameters"), "parameters")
    calibration = params.get("calibration")
    if calibration is not None and not isinstance(calibration, (str, dict)):
        raise ProtocolError("parameters.calibration must be the calibration's JSON, as an object or a string")
    if isinstance(calibration, dict):
        try:
            check_depth(calibration)
        except ValueError as e:
            raise ProtocolError(f"parameters.{e}") from None
        calibration = json.dumps(calibration)
    quality = params.get("quality")
    if quality is not None and quality not in QUALITIES:
        raise ProtocolError(f"parameters.quality must be one of {list(QUALITIES)}, not {json.dumps(quality)[:40]}")
    default_binary = _flag(params, "binary_data_output", False, "parameters")
    requested = doc.get("outputs")
    if requested is None:
        outputs, binary = list(available_outputs), {n: default_binary for n in available_outputs}
    else:
        if not isinstance(requested, list) or not all(isinstance(o, dict) for o in requested):
            raise ProtocolError("'outputs' must be a list of objects")
        if not requested:
            raise ProtocolError("'outputs' is empty: name at least one output, or leave 'outputs' out for all")
        outputs, binary = [], {}
        for o in requested:
            name = o.get("name")
            if name not in available_outputs:
                raise ProtocolError(f"unknown output {name!r}; this model has {available_outputs}")
            outputs.append(name)
            binary[name] = _flag(_object(o.get("parameters"), f"output {name!r}: parameters"), "binary_data",
                                 default_binary, f"output {name!r}: parameters")
    # An answer in JSON costs ~10 bytes of text per value (a 4096x3072 disparity: 250 MB): past
    # ``max_json_values`` it is refused before any work; binary outputs have no such limit.
    in_json = sum(1 for n in outputs if not binary[n]) * shapes["left"][0] * shapes["left"][1]
    if in_json > max_json_values:
        raise ProtocolError(f"{in_json} output values in JSON exceed the {max_json_values} allowed "
                            "(DBSTEREO_MAX_JSON_OUTPUT_VALUES): ask for binary_data_output")
    rid = doc.get("id")
    if rid is not None and not isinstance(rid, str):
        raise ProtocolError(f"'id' must be a string (it is echoed as given), not {json.dumps(rid)[:40]}")
    return InferRequest(rid, arrays["left"], arrays["right"], outputs, binary, calibration, quality)


_PLACEHOLDER = "\x00data-%d\x00"  # cannot occur in a model name, a version or an id


def _json_numbers(flat: np.ndarray) -> str:
    """A JSON array of the values (non-finite ones as null), written in chunks of JSON_CHUNK so
    that no single call holds the GIL for long."""
    parts = []
    for i in range(0, flat.size, JSON_CHUNK):
        values = flat[i : i + JSON_CHUNK].tolist()
        parts.append(json.dumps([v if math.isfinite(v) else None for v in values], separators=(",", ":"))[1:-1])
    return "[" + ",".join(p for p in parts if p) + "]"


def write_response(req: InferRequest, model: str, version: str, tensors: dict[str, np.ndarray],
                   quality: str | None = None) -> tuple[bytes, dict[str, str], str]:
    """(body, headers, media type) of the answer: FP32 tensors, binary where asked; the profile
    that ran as ``parameters.quality``."""
    outs: list[dict] = []
    blobs: list[bytes] = []
    texts: list[str] = []
    for name in req.outputs:
        arr = np.ascontiguousarray(tensors[name], dtype="<f4")
        entry: dict = {"name": name, "datatype": "FP32", "shape": list(arr.shape)}
        if req.binary.get(name):
            raw = arr.tobytes()
            entry["parameters"] = {"binary_data_size": len(raw)}
            blobs.append(raw)
        else:
            entry["data"] = _PLACEHOLDER % len(texts)
            texts.append(_json_numbers(arr.reshape(-1)))
        outs.append(entry)
    doc: dict = {"model_name": model, "model_version": version, "outputs": outs}
    if quality is not None:
        doc["parameters"] = {"quality": quality}
    if req.id is not None:
        doc["id"] = req.id
    text = json.dumps(doc, separators=(",", ":"))
    for k, numbers in enumerate(texts):
        text = text.replace(json.dumps(_PLACEHOLDER % k), numbers, 1)
    head = text.encode()
    if not blobs:
        return head, {}, "application/json"
    return head + b"".join(blobs), {"Inference-Header-Content-Length": str(len(head))}, "application/octet-stream"
