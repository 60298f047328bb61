"""Image size from the first bytes of a file, for every format the service accepts.

The pixel cap must be enforced before anything is decoded, so the size has to come from the
header alone. Each size reader below walks only the few fields its format stores the size in;
none allocates more than the header. ``jpeg_markers`` past a start-of-scan (the scan counter's
walk, not the size reader's) finds the markers in the entropy-coded data with one vectorised
pass, which allocates a few temporary arrays the size of the file. (This replaced Pillow, a 22 MB
dependency used for nothing else.)
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator

import numpy as np

# A run of 0xFF fill bytes, skipped in one C-speed step, not one loop turn per byte.
_FILL = re.compile(rb"\xff+")


def _marker_offsets(data: bytes) -> np.ndarray:
    """Offsets of every 0xFF that starts a marker: followed by neither a stuffed 0x00, a restart
    marker (0xD0-0xD7) nor another 0xFF. One vectorised pass (numpy releases the GIL), so
    entropy-coded data full of 0xFF00 or 0xFFFF costs milliseconds, not a Python turn per pair."""
    a = np.frombuffer(data, np.uint8)
    nxt = a[1:]
    starts = (a[:-1] == 0xFF) & (((nxt >= 0x01) & (nxt <= 0xCF)) | ((nxt >= 0xD8) & (nxt <= 0xFE)))
    return np.flatnonzero(starts)


class HeaderError(ValueError):
    """The bytes start like the format but its size fields are missing or inconsistent."""


def sniff_format(data: bytes) -> str | None:
    """The format from its magic bytes, or None."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "PNG"
    if data.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    if data.startswith(b"BM"):
        return "BMP"
    if data.startswith((b"II*\x00", b"MM\x00*")):
        return "TIFF"
    if len(data) >= 12 and data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WEBP"
    return None


def _need(data: bytes, end: int, what: str) -> None:
    if len(data) < end:
        raise HeaderError(f"truncated before the {what}")


def _png(data: bytes) -> tuple[int, int]:
    _need(data, 24, "IHDR chunk")
    if data[12:16] != b"IHDR":
        raise HeaderError("first chunk is not IHDR")
    w, h = struct.unpack(">II", data[16:24])
    return w, h


# Start-of-frame markers (baseline, extended, progressive, lossless; Huffman and arithmetic).
_SOF = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))


def jpeg_markers(data: bytes) -> Iterator[tuple[int | None, int]]:
    """(marker, offset of its 0xFF) for each segment after SOI, in file order, the entropy-coded
    data after each start-of-scan skipped; ends after EOI or at the end of the data, and yields
    (None, offset) first if it meets a byte that is not a marker. Reads no pixel data."""
    i, n = 2, len(data)
    offsets: np.ndarray | None = None  # of the markers in entropy-coded data, found at the first scan
    while i + 4 <= n:
        if data[i] != 0xFF:
            yield None, i
            return
        if data[i + 1] == 0xFF:  # fill bytes: go to the last 0xFF of the run
            run = _FILL.match(data, i)
            assert run is not None  # data[i] is 0xFF
            i = run.end() - 1
            if i + 4 > n:
                return
        marker = data[i + 1]
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            i += 2
            continue
        yield marker, i
        if marker == 0xD9:  # end of image
            return
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
        if marker != 0xDA:
            continue
        # Entropy-coded data runs to the next marker that is not 0xFF00 or a restart.
        if offsets is None:
            offsets = _marker_offsets(data)
        k = int(np.searchsorted(offsets, i))
        if k == len(offsets):
            return
        i = int(offsets[k])


def _jpeg(data: bytes) -> tuple[int, int]:
    for marker, i in jpeg_markers(data):
        if marker is None:
            raise HeaderError(f"expected a marker at byte {i}")
        if marker in (0xD9, 0xDA):
            raise HeaderError("no frame header before the image data")
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if length < 2:
            raise HeaderError(f"segment length {length} at byte {i}")
        if marker in _SOF:
            _need(data, i + 9, "frame header")
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
    raise HeaderError("truncated before the frame header")


def _bmp(data: bytes) -> tuple[int, int]:
    _need(data, 18, "DIB header")
    (dib,) = struct.unpack("<I", data[14:18])
    if dib == 12:  # OS/2 BITMAPCOREHEADER: 16-bit sizes
        _need(data, 22, "DIB header")
        w, h = struct.unpack("<HH", data[18:22])
        return w, h
    if dib < 40:
        raise HeaderError(f"DIB header of {dib} bytes")
    _need(data, 26, "DIB header")
    w, h = struct.unpack("<ii", data[18:26])
    return w, abs(h)  # a negative height means rows are stored top-down


def _tiff(data: bytes) -> tuple[int, int]:
    order = "<" if data[:2] == b"II" else ">"
    _need(data, 8, "IFD offset")
    (ifd,) = struct.unpack(order + "I", data[4:8])
    _need(data, ifd + 2, "first IFD")
    (count,) = struct.unpack(order + "H", data[ifd : ifd + 2])
    size: dict[int, int] = {}
    for k in range(count):
        at = ifd + 2 + 12 * k
        _need(data, at + 12, "IFD entries")
        tag, typ = struct.unpack(order + "HH", data[at : at + 4])
        if tag not in (256, 257):
            continue
        # libtiff (OpenCV's decoder) keeps the first entry of a tag; a reader that kept another
        # would check a size the decoder never uses. A repeated size tag is refused outright.
        if tag in size:
            raise HeaderError(f"the IFD repeats {'ImageWidth' if tag == 256 else 'ImageLength'}")
        if typ == 3:  # SHORT, left-justified in the value field
            (size[tag],) = struct.unpack(order + "H", data[at + 8 : at + 10])
        elif typ == 4:  # LONG
            (size[tag],) = struct.unpack(order + "I", data[at + 8 : at + 12])
        else:
            raise HeaderError(f"size tag {tag} has type {typ}")
    if 256 not in size or 257 not in size:
        raise HeaderError("first IFD has no ImageWidth/ImageLength")
    return size[256], size[257]


def _webp(data: bytes) -> tuple[int, int]:
    _need(data, 30, "first chunk")
    chunk = data[12:16]
    if chunk == b"VP8 ":  # lossy: key-frame start code, then 14-bit sizes
        if data[23:26] != b"\x9d\x01\x2a":
            raise HeaderError("VP8 key frame start code missing")
        w, h = struct.unpack("<HH", data[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":  # lossless: signature 0x2f, then (w-1, h-1) in 14 bits each
        if data[20] != 0x2F:
            raise HeaderError("VP8L signature missing")
        (bits,) = struct.unpack("<I", data[21:25])
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":  # extended: 24-bit canvas sizes minus one
        return int.from_bytes(data[24:27], "little") + 1, int.from_bytes(data[27:30], "little") + 1
    raise HeaderError(f"unknown first chunk {chunk!r}")


_READERS = {"PNG": _png, "JPEG": _jpeg, "BMP": _bmp, "TIFF": _tiff, "WEBP": _webp}


def image_size(data: bytes, fmt: str) -> tuple[int, int]:
    """(width, height) of ``data`` in format ``fmt`` (from :func:`sniff_format`); HeaderError if the
    header is truncated or inconsistent."""
    return _READERS[fmt](data)
