"""The header readers that enforce the pixel cap before decoding: each format's size fields,
checked against what OpenCV writes and decodes, and broken headers refused."""

import struct

import cv2
import numpy as np
import pytest

from service.image_header import HeaderError, image_size, sniff_format

H, W = 37, 53  # odd sizes, so swapped or off-by-one fields show


def _image(channels: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (H, W, channels) if channels > 1 else (H, W), dtype=np.uint8)


@pytest.mark.parametrize(
    "ext,params,channels,fmt",
    [
        (".png", [], 3, "PNG"),
        (".png", [], 1, "PNG"),
        (".jpg", [], 3, "JPEG"),
        (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], 3, "JPEG"),
        (".bmp", [], 3, "BMP"),
        (".tiff", [], 3, "TIFF"),
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 80], 3, "WEBP"),
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 101], 3, "WEBP"),  # lossless: VP8L
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 80], 4, "WEBP"),  # alpha: VP8X
    ],
)
def test_size_matches_what_opencv_writes_and_decodes(ext, params, channels, fmt):
    ok, buf = cv2.imencode(ext, _image(channels), params)
    assert ok
    data = buf.tobytes()
    assert sniff_format(data) == fmt
    assert image_size(data, fmt) == (W, H)
    decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    assert decoded.shape[:2] == (H, W)


def test_top_down_bmp_reports_a_positive_height():
    ok, buf = cv2.imencode(".bmp", _image(3))
    data = bytearray(buf.tobytes())
    data[22:26] = struct.pack("<i", -H)
    assert image_size(bytes(data), "BMP") == (W, H)


def test_big_endian_tiff_with_short_and_long_size_tags():
    ifd = struct.pack(">H", 2) + struct.pack(">HHIHH", 256, 3, 1, W, 0) + struct.pack(">HHII", 257, 4, 1, H)
    data = b"MM\x00*" + struct.pack(">I", 8) + ifd + b"\x00\x00\x00\x00"
    assert sniff_format(data) == "TIFF"
    assert image_size(data, "TIFF") == (W, H)


@pytest.mark.parametrize("ext,fmt", [(".png", "PNG"), (".jpg", "JPEG"), (".bmp", "BMP"), (".tiff", "TIFF"),
                                     (".webp", "WEBP")])
def test_truncated_headers_are_refused(ext, fmt):
    ok, buf = cv2.imencode(ext, _image(3))
    data = buf.tobytes()
    for cut in (10, 20):  # every format keeps its size fields past byte 20
        with pytest.raises(HeaderError):
            image_size(data[:cut], fmt)


def test_jpeg_without_a_frame_header_is_refused():
    # SOI, a comment segment, then start of scan: no SOF to read a size from.
    data = b"\xff\xd8" + b"\xff\xfe\x00\x05abc" + b"\xff\xda\x00\x02"
    with pytest.raises(HeaderError, match="no frame header"):
        image_size(data, "JPEG")


def test_unknown_magic_is_not_sniffed():
    assert sniff_format(b"GIF89a" + bytes(20)) is None
    assert sniff_format(b"RIFF\x00\x00\x00\x00WAVE") is None
