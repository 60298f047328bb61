"""Python client of dbstereo-service, torch-free: numpy arrays or files in, numpy arrays out.

One connection pool per client; every request carries the deadline header; 503 answers (queue
full, draining) are retried after their ``Retry-After``, and refused connections after a short
backoff, at most ``retries`` times (inference has no side effects, so a retry is always safe);
any other error raises :class:`StereoError` carrying the RFC 9457 problem type.

    with StereoClient("http://127.0.0.1:8000") as c:
        disp = c.disparity("left.png", "right.png")             # (H, W) float32 pixels, NaN = invalid
        disp, conf = c.disparity_and_confidence(left, right)     # numpy images work too
        xyz, rgb = c.pointcloud(left, right, fx=700, cx=320, cy=240, baseline=0.12)
        disp = c.disparity(left, right, quality="fast")          # a profile (GET /v1/models lists them)

``StereoClient(url, quality="fast")`` sends that quality with every pair it does not name one for.
"""

from __future__ import annotations

import asyncio
import io
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from .client_errors import StereoError

Image = str | Path | bytes | np.ndarray
__all__ = ["AsyncStereoClient", "StereoClient", "StereoError", "parse_ply"]


def _encode(img: Image, field_name: str) -> tuple[str, bytes, str]:
    """(filename, bytes, media type) for the multipart form; arrays are sent as lossless PNG."""
    if isinstance(img, np.ndarray):
        import cv2

        arr = img if img.ndim == 2 else img[..., ::-1]  # RGB -> OpenCV's BGR
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ValueError(f"{field_name}: could not encode an array of shape {img.shape} as PNG")
        return f"{field_name}.png", buf.tobytes(), "image/png"
    if isinstance(img, bytes):
        return f"{field_name}.bin", img, "application/octet-stream"
    path = Path(img)
    return path.name, path.read_bytes(), "application/octet-stream"


@dataclass
class Call:
    """One request, transport-free: the sync and async clients both send it."""

    path: str
    fields: dict[str, str]
    files: dict[str, tuple[str, bytes, str]]
    parse: Callable[[httpx.Response], Any]
    headers: dict[str, str] = field(default_factory=dict)


def _fields(**kw: Any) -> dict[str, str]:
    return {k: str(v) for k, v in kw.items() if v is not None}


def _error(r: httpx.Response) -> StereoError:
    try:
        doc = r.json()
    except ValueError:
        doc = {}
    return StereoError(r.status_code, doc.get("type", f"/problems/http-{r.status_code}"), doc.get("title", ""),
                       doc.get("detail", r.text[:300]))


def _npy(r: httpx.Response) -> np.ndarray:
    return np.load(io.BytesIO(r.content), allow_pickle=False)


def _npz(r: httpx.Response) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def parse_ply(data: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) float32 points and (N, 3) uint8 colours (or None) from the service's binary PLY."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    names = [line.split()[2] for line in header if line.startswith("property")]
    fields = [(nm, "<f4" if nm in ("x", "y", "z") else "u1") for nm in names]
    rec = np.frombuffer(data, dtype=fields, count=n, offset=end)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    colors = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1) if "red" in names else None
    return pts, colors


def calibration_text(calibration: Any) -> str | None:
    """The ``calibration`` form field from a dict (the JSON format), a StereoCalibration, a file
    (JSON, or OpenCV FileStorage YAML/XML) or JSON text."""
    import json
    from pathlib import Path

    if calibration is None or isinstance(calibration, str) and calibration.lstrip().startswith("{"):
        return calibration
    if isinstance(calibration, dict):
        return json.dumps(calibration)
    if hasattr(calibration, "to_json"):
        return json.dumps(calibration.to_json())
    from .calibration import read_calibration

    return json.dumps(read_calibration(Path(calibration)).to_json())


class _Calls:
    """The service's operations as :class:`Call` objects."""

    def __init__(self, model: str | None, rig: str | None = None, calibration: Any = None,
                 quality: str | None = None) -> None:
        self.model, self.quality = model, quality
        # Every pair the client sends is raw from this rig (rectified by the service) when given.
        self.rig, self.calibration = rig, calibration_text(calibration)

    def _pair(self, path: str, left: Image, right: Image, parse: Callable, **kw: Any) -> Call:
        kw.setdefault("model", self.model)
        if path != "/v1/rectify":  # no model runs there
            kw.setdefault("quality", self.quality)
        if "calibration" in kw:
            kw["calibration"] = calibration_text(kw["calibration"])
        if "rig" not in kw and "calibration" not in kw:
            kw["rig"], kw["calibration"] = self.rig, self.calibration
        return Call(path, _fields(**kw), {"left": _encode(left, "left"), "right": _encode(right, "right")}, parse)

    def raw(self, path: str, left: Image, right: Image, **kw: Any) -> Call:
        return self._pair(path, left, right, lambda r: r.content, **kw)

    def disparity(self, left: Image, right: Image, **kw: Any) -> Call:
        return self._pair("/v1/disparity", left, right, _npy, format="npy", **kw)

    def disparity_and_confidence(self, left: Image, right: Image, **kw: Any) -> Call:
        def parse(r: httpx.Response) -> tuple[np.ndarray, np.ndarray | None]:
            z = _npz(r)
            return z["disparity"], z.get("confidence")

        return self._pair("/v1/disparity", left, right, parse, format="npz", **kw)

    def depth(self, left: Image, right: Image, fx: float | None = None, baseline: float | None = None,
              doffs: float | None = None, **kw: Any) -> Call:
        """fx and baseline, or none of them with a rig or calibration (its rectified camera)."""
        return self._pair("/v1/depth", left, right, _npy, format="npy", fx=fx, baseline=baseline, doffs=doffs, **kw)

    def rectify(self, left: Image, right: Image, **kw: Any) -> Call:
        return self._pair("/v1/rectify", left, right, _npz, format="npz", **kw)

    def pointcloud(self, left: Image, right: Image, *, Q: np.ndarray | list[float] | None = None, **kw: Any) -> Call:
        if Q is not None:
            kw["Q"] = ",".join(repr(float(v)) for v in np.asarray(Q, dtype=float).reshape(-1))
        return self._pair("/v1/pointcloud", left, right, lambda r: parse_ply(r.content), **kw)


class _Policy:
    """Retry and deadline rules shared by both clients."""

    def __init__(self, timeout: float, retries: int, max_retry_wait: float, api_key: str | None = None) -> None:
        self.timeout, self.retries, self.max_retry_wait = timeout, retries, max_retry_wait
        self.api_key = api_key

    def headers(self) -> dict[str, str]:
        return {"X-Request-Timeout-Ms": str(int(self.timeout * 1000)), "Accept": "*/*",
                **({"X-API-Key": self.api_key} if self.api_key else {})}

    def settle(self, call: Call, response: httpx.Response | None, error: Exception | None, attempt: int
               ) -> tuple[bool, Any, float]:
        """(done, result, seconds to wait before the next try) after one try; raises when the
        answer is final and not a success."""
        if response is not None and response.status_code == 200:
            return True, call.parse(response), 0.0
        wait = self.wait_after(attempt, response)
        if wait is None:
            if response is None:
                assert error is not None
                raise error
            raise _error(response)
        return False, None, wait

    def wait_after(self, attempt: int, response: httpx.Response | None) -> float | None:
        """Seconds to wait before the next try, or None to give up and report."""
        if attempt >= self.retries:
            return None
        if response is None:  # connection refused or reset: back off briefly
            return min(0.2 * 2 ** attempt, self.max_retry_wait)
        if response.status_code != 503:
            return None
        try:
            return min(max(float(response.headers.get("retry-after", "1")), 0.0), self.max_retry_wait)
        except ValueError:
            return min(1.0, self.max_retry_wait)


class StereoClient:
    """Synchronous client; thread-safe (one httpx pool), usable as a context manager."""

    def __init__(self, url: str = "http://127.0.0.1:8000", *, model: str | None = None, timeout: float = 30.0,
                 retries: int = 3, max_retry_wait: float = 10.0, rig: str | None = None, calibration: Any = None,
                 quality: str | None = None, api_key: str | None = None) -> None:
        self._policy = _Policy(timeout, retries, max_retry_wait, api_key)
        self._calls = _Calls(model, rig, calibration, quality)
        self._http = httpx.Client(base_url=url, timeout=timeout + 5.0, headers=self._policy.headers())
        self._url = url

    def _send(self, call: Call) -> Any:
        for attempt in range(self._policy.retries + 1):
            response, error = None, None
            try:
                response = self._http.post(call.path, data=call.fields, files=call.files)
            except (httpx.ConnectError, httpx.RemoteProtocolError) as e:
                error = e
            done, result, wait = self._policy.settle(call, response, error, attempt)
            if done:
                return result
            time.sleep(wait)
        raise AssertionError("unreachable: the last attempt settles or raises")

    def raw(self, path: str, left: Image, right: Image, **fields: Any) -> bytes:
        """The response body as the server encoded it (any route, any format)."""
        return self._send(self._calls.raw(path, left, right, **fields))

    def disparity(self, left: Image, right: Image, **fields: Any) -> np.ndarray:
        """(H, W) float32 disparity in pixels, NaN where invalid (e.g. below ``min_confidence``)."""
        return self._send(self._calls.disparity(left, right, **fields))

    def disparity_and_confidence(self, left: Image, right: Image, **fields: Any
                                 ) -> tuple[np.ndarray, np.ndarray | None]:
        return self._send(self._calls.disparity_and_confidence(left, right, **fields))

    def depth(self, left: Image, right: Image, fx: float | None = None, baseline: float | None = None,
              doffs: float | None = None, **fields: Any) -> np.ndarray:
        """(H, W) float32 depth in metres, 0 where invalid."""
        return self._send(self._calls.depth(left, right, fx, baseline, doffs, **fields))

    def pointcloud(self, left: Image, right: Image, **fields: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """(N, 3) float32 points in metres and (N, 3) uint8 RGB colours; pass fx, cx, cy, baseline
        (fy, doffs, stride, min_confidence optional) or ``Q``."""
        return self._send(self._calls.pointcloud(left, right, **fields))

    def rectify(self, left: Image, right: Image, **fields: Any) -> dict[str, np.ndarray]:
        """The raw pair rectified with the client's (or ``rig=`` / ``calibration=``) calibration:
        ``left``, ``right`` (the rectified images), ``Q``, ``P1``, ``P2``."""
        return self._send(self._calls.rectify(left, right, **fields))

    def stream(self, frames: Iterable[tuple[Image, Image]], model: str | None = None, *, in_flight: int = 2,
               prior: bool = True, **settings: Any) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
        """Pairs through one ``/v1/stream`` session (stream_client.py): ``(disparity,
        confidence)`` per frame, in order, float32 H x W with NaN where invalid; ``in_flight``
        frames are sent ahead of the answers (the server then never drops one). ``settings``:
        the session's (``quality``, ``min_confidence``, ``rig``, ``calibration``); ``prior``:
        the temporal prior (dbstereo/runtime/temporal.py). A close that asks the client to
        reconnect (a drain, a restart) reconnects and sends again what was not answered."""
        from .stream_client import stream_frames

        opening = {"model": model or self._calls.model, "quality": settings.pop("quality", self._calls.quality),
                   "prior": prior, **settings}
        if opening.get("calibration") is not None:
            opening["calibration"] = calibration_text(opening["calibration"])
        elif "rig" not in settings and self._calls.rig is not None:
            opening["rig"] = self._calls.rig
        elif "rig" not in settings and self._calls.calibration is not None:
            opening["calibration"] = self._calls.calibration
        yield from stream_frames(self._url, frames, opening, in_flight=in_flight, retries=self._policy.retries,
                                 headers={k: v for k, v in self._policy.headers().items() if k == "X-API-Key"},
                                 timeout=self._policy.timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> StereoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncStereoClient:
    """The same operations for asyncio; one pool, as a context manager (``async with``)."""

    def __init__(self, url: str = "http://127.0.0.1:8000", *, model: str | None = None, timeout: float = 30.0,
                 retries: int = 3, max_retry_wait: float = 10.0, rig: str | None = None, calibration: Any = None,
                 quality: str | None = None, api_key: str | None = None) -> None:
        self._policy = _Policy(timeout, retries, max_retry_wait, api_key)
        self._calls = _Calls(model, rig, calibration, quality)
        self._http = httpx.AsyncClient(base_url=url, timeout=timeout + 5.0, headers=self._policy.headers())

    async def _send(self, call: Call) -> Any:
        for attempt in range(self._policy.retries + 1):
            response, error = None, None
            try:
                response = await self._http.post(call.path, data=call.fields, files=call.files)
            except (httpx.ConnectError, httpx.RemoteProtocolError) as e:
                error = e
            done, result, wait = self._policy.settle(call, response, error, attempt)
            if done:
                return result
            await asyncio.sleep(wait)
        raise AssertionError("unreachable: the last attempt settles or raises")

    async def raw(self, path: str, left: Image, right: Image, **fields: Any) -> bytes:
        return await self._send(self._calls.raw(path, left, right, **fields))

    async def disparity(self, left: Image, right: Image, **fields: Any) -> np.ndarray:
        return await self._send(self._calls.disparity(left, right, **fields))

    async def disparity_and_confidence(self, left: Image, right: Image, **fields: Any
                                       ) -> tuple[np.ndarray, np.ndarray | None]:
        return await self._send(self._calls.disparity_and_confidence(left, right, **fields))

    async def depth(self, left: Image, right: Image, fx: float | None = None, baseline: float | None = None,
                    doffs: float | None = None, **fields: Any) -> np.ndarray:
        return await self._send(self._calls.depth(left, right, fx, baseline, doffs, **fields))

    async def pointcloud(self, left: Image, right: Image, **fields: Any) -> tuple[np.ndarray, np.ndarray | None]:
        return await self._send(self._calls.pointcloud(left, right, **fields))

    async def rectify(self, left: Image, right: Image, **fields: Any) -> dict[str, np.ndarray]:
        return await self._send(self._calls.rectify(left, right, **fields))

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncStereoClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
