"""PNG bytes: the size from the header, a checked decode, and KITTI's uint16 disparity encoding.

KITTI stores disparity as a uint16 PNG with value = round(256 * d) and 0 = no measurement, so the
largest storable disparity is 65535 / 256 = 255.996 px.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Disparity scale of KITTI's uint16 PNGs: stored value = round(DISPARITY_SCALE * d).
DISPARITY_SCALE = 256.0
#: The largest disparity a uint16 PNG can hold, px.
MAX_STORABLE_DISPARITY = np.iinfo(np.uint16).max / DISPARITY_SCALE
#: zlib level 1: sparse disparity maps compress as well as at the default level, and faster.
_FAST_COMPRESSION = [cv2.IMWRITE_PNG_COMPRESSION, 1]
_IHDR_END = 24  # signature (8) + chunk length (4) + "IHDR" (4) + width (4) + height (4)


def png_size(data: bytes, path: str | Path) -> tuple[int, int]:
    """PNG bytes -> (width, height) px, read from the IHDR header without decoding."""
    if len(data) < _IHDR_END or not data.startswith(PNG_SIGNATURE) or data[12:16] != b"IHDR":
        raise InputError(path, "not a PNG file (bad signature or header)")
    width, height = struct.unpack(">II", data[16:_IHDR_END])
    if width == 0 or height == 0:
        raise InputError(path, f"PNG header gives an empty image ({width}x{height})")
    return int(width), int(height)


def decode_png(data: bytes, path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """PNG bytes -> (H, W[, C]) array as stored (BGR order for colour); InputError if corrupt."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise InputError(path, "PNG does not decode (corrupt or truncated)")
    return image


def encode_disparity_png(disparity: np.ndarray) -> bytes:
    """disparity (H, W) float px, 0 = none -> uint16 PNG bytes, value round(256 d).

    Values that round to 0 or exceed MAX_STORABLE_DISPARITY must be removed by the caller; they
    raise here rather than being stored wrongly.
    """
    scaled = np.rint(np.asarray(disparity, dtype=np.float64) * DISPARITY_SCALE)
    if scaled.min(initial=0) < 0 or scaled.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError("disparity outside [0, 255.996] px cannot be stored as a KITTI PNG")
    ok, encoded = cv2.imencode(".png", scaled.astype(np.uint16), _FAST_COMPRESSION)
    if not ok:
        raise RuntimeError("OpenCV failed to encode a disparity PNG")
    return encoded.tobytes()


def decode_disparity_png(data: bytes, path: str | Path = "<disparity png>") -> np.ndarray:
    """KITTI uint16 disparity PNG bytes -> (H, W) float32 px, 0 = no measurement."""
    image = decode_png(data, path)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise InputError(
            path, f"disparity PNG must be 16-bit grey, got {image.dtype} {image.shape}"
        )
    return image.astype(np.float32) / np.float32(DISPARITY_SCALE)
