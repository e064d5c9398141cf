"""PNG bytes: the size from the header, a checked decode, and KITTI's uint16 disparity encoding.

KITTI stores disparity as a uint16 PNG with value = round(256 * d) and 0 = no measurement, so the
largest storable disparity is 65535 / 256 = 255.996 px and the smallest 0.5 / 256 px (below it the
value rounds to "no measurement"). This module is the one owner of that codec: values
(disparity_to_png_values, png_values_to_disparity) and bytes (encode_disparity_png,
decode_disparity_png); the LiDAR stage and the synthetic renderer both use it.

uint16 maps are written here rather than by OpenCV: a grey 16-bit PNG is three chunks around one
zlib stream, and ISA-L's deflate (`isal`) at level 1 compresses a sparse KITTI map in 0.5 ms where
OpenCV's fastest setting (zlib level 1, run-length, no row filter) took 3.0 ms, for 11 % more
bytes (58.5 against 52.7 kB). Decoding stays with OpenCV (libpng), which checks what we write.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import imagecodecs
import numpy as np
from isal import isal_zlib

from pipeline.io.errors import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Disparity scale of KITTI's uint16 PNGs: stored value = round(DISPARITY_SCALE * d).
DISPARITY_SCALE = 256.0
#: The largest disparity a uint16 PNG can hold, px.
MAX_STORABLE_DISPARITY = np.iinfo(np.uint16).max / DISPARITY_SCALE
#: The smallest disparity a uint16 PNG keeps distinct from "no measurement", px.
MIN_STORABLE_DISPARITY = 0.5 / DISPARITY_SCALE
#: ISA-L deflate level of uint16 maps: 1 is as small as 2 and 8x faster than 3 (0 is 23 % larger).
_ISAL_LEVEL = 1
#: IHDR of a grey 16-bit image after width and height: bit depth, colour type 0 (grey),
#: compression 0 (deflate), filter method 0, no interlace.
_GREY16_IHDR_TAIL = bytes([16, 0, 0, 0, 0])
#: Each scanline's filter type byte: 0, no filter (filters cost time and gain little on sparse
#: maps).
_NO_FILTER = 0
_IHDR_END = 24  # signature (8) + chunk length (4) + "IHDR" (4) + width (4) + height (4)
_CHUNK_OVERHEAD = 12  # length (4) + type (4) + CRC (4)
_CHUNK_HEAD = struct.Struct(">I4s")  # a chunk's length and type
_IHDR_KIND = slice(24, 26)  # bit depth and colour type, after width and height
_RGB8, _GREY16 = bytes([8, 2]), bytes([16, 0])  # (bit depth, colour type) of the fast decodes
_CHUNK_CRC = struct.Struct(">I")


def png_size(data: bytes, path: str | Path) -> tuple[int, int]:
    """PNG bytes -> (width, height) px, read from the IHDR header without decoding."""
    if len(data) < _IHDR_END or not data.startswith(PNG_SIGNATURE) or data[12:16] != b"IHDR":
        raise InputError(path, "not a PNG file (bad signature or header)")
    width, height = struct.unpack(">II", data[16:_IHDR_END])
    if width == 0 or height == 0:
        raise InputError(path, f"PNG header gives an empty image ({width}x{height})")
    return int(width), int(height)


def check_png_chunks(data: bytes, path: str | Path) -> None:
    """Check a PNG's structure without inflating it: every chunk complete with a correct CRC-32,
    IHDR first, image data present, IEND last. Any truncation or flipped byte fails here, as it
    fails libpng's own checks, at a small fraction of a decode's cost (ISA-L's CRC-32, the same
    values as zlib's at 3.6x its speed here: 0.2 against 0.75 ms for a KITTI image's 1.4 MB)."""
    png_size(data, path)
    view = memoryview(data)  # chunk bodies are checked in place, not copied
    position, seen_data, end = len(PNG_SIGNATURE), False, len(data)
    while True:
        if position + _CHUNK_OVERHEAD > end:
            raise InputError(path, "PNG does not decode (truncated: no IEND chunk)")
        length, kind = _CHUNK_HEAD.unpack_from(data, position)
        body_end = position + 8 + length
        if body_end + 4 > end:
            raise InputError(path, f"PNG does not decode (truncated inside a {kind!r} chunk)")
        (crc,) = _CHUNK_CRC.unpack_from(data, body_end)
        if isal_zlib.crc32(view[position + 4 : body_end]) != crc:
            raise InputError(path, f"PNG does not decode (CRC error in a {kind!r} chunk)")
        seen_data |= kind == b"IDAT"
        position = body_end + 4
        if kind == b"IEND":
            break
    if not seen_data:
        raise InputError(path, "PNG does not decode (no image data)")


def decode_png(data: bytes, path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """PNG bytes -> (H, W[, C]) array as stored (BGR order for colour); InputError if corrupt."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise InputError(path, "PNG does not decode (corrupt or truncated)")
    return image


def decode_rgb_png(data: bytes, path: str | Path) -> np.ndarray:
    """Colour PNG bytes -> (H, W, 3) uint8 RGB (grey, alpha and 16-bit PNGs converted as OpenCV's
    IMREAD_COLOR does); InputError if corrupt."""
    if data[_IHDR_KIND] == _RGB8:
        image = _fast_decode(data, path)
        if image.ndim == 3 and image.shape[2] == 3:  # not expanded (a tRNS chunk gives RGBA)
            return image
    return decode_png(data, path, cv2.IMREAD_COLOR)[..., ::-1]


def _fast_decode(data: bytes, path: str | Path) -> np.ndarray:
    """PNG bytes of an 8-bit RGB or 16-bit grey image -> its array, by imagecodecs' libpng."""
    try:
        return imagecodecs.png_decode(data)
    except (imagecodecs.PngError, ValueError):
        raise InputError(path, "PNG does not decode (corrupt or truncated)") from None


def storable_disparity(disparity: np.ndarray) -> np.ndarray:
    """disparity (...) float px -> (...) bool, whether a KITTI PNG can hold it: in
    [MIN_STORABLE_DISPARITY, MAX_STORABLE_DISPARITY] (False for 0, negatives and NaN)."""
    disparity = np.asarray(disparity)
    return (disparity >= MIN_STORABLE_DISPARITY) & (disparity <= MAX_STORABLE_DISPARITY)


def disparity_to_png_values(disparity: np.ndarray) -> np.ndarray:
    """disparity (...) float px -> (...) uint16 KITTI PNG values round(256 d), 0 (no measurement)
    wherever storable_disparity is False. The inverse of png_values_to_disparity up to the
    1/512 px rounding."""
    disparity = np.asarray(disparity, dtype=np.float64)
    scaled = np.where(storable_disparity(disparity), np.rint(disparity * DISPARITY_SCALE), 0)
    return scaled.astype(np.uint16)


def png_values_to_disparity(values: np.ndarray) -> np.ndarray:
    """values (...) uint16 KITTI PNG values -> (...) float32 px, value / 256, 0 = no measurement."""
    return np.asarray(values).astype(np.float32) / np.float32(DISPARITY_SCALE)


def encode_disparity_png(disparity: np.ndarray) -> bytes:
    """disparity (H, W) float px, 0 = none -> uint16 PNG bytes of disparity_to_png_values.

    Values below MIN_STORABLE_DISPARITY (0 among them) are stored as "no measurement"; negative,
    NaN or above MAX_STORABLE_DISPARITY ones must be handled by the caller: they raise here
    rather than being stored wrongly.
    """
    disparity = np.asarray(disparity, dtype=np.float64)
    if not np.all((disparity >= 0) & (disparity <= MAX_STORABLE_DISPARITY)):
        raise ValueError(
            f"disparity outside [0, {MAX_STORABLE_DISPARITY}] px (or NaN) cannot be stored "
            "as a KITTI PNG"
        )
    return encode_uint16_png(disparity_to_png_values(disparity))


def encode_uint16_png(values: np.ndarray) -> bytes:
    """values (H, W) uint16 -> grey 16-bit PNG bytes."""
    if values.dtype != np.uint16 or values.ndim != 2:
        raise ValueError(f"expected an (H, W) uint16 array, got {values.dtype} {values.shape}")
    height, width = values.shape
    scanlines = np.empty((height, 1 + 2 * width), dtype=np.uint8)
    scanlines[:, 0] = _NO_FILTER
    scanlines[:, 1:] = values.astype(">u2").view(np.uint8).reshape(height, 2 * width)
    header = struct.pack(">II", width, height) + _GREY16_IHDR_TAIL
    image_data = isal_zlib.compress(scanlines.tobytes(), _ISAL_LEVEL)
    return b"".join(
        [PNG_SIGNATURE, _chunk(b"IHDR", header), _chunk(b"IDAT", image_data), _chunk(b"IEND", b"")]
    )


def _chunk(kind: bytes, body: bytes) -> bytes:
    """One PNG chunk: length, type, body, CRC-32 of type and body."""
    crc = isal_zlib.crc32(body, isal_zlib.crc32(kind))
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)


def decode_disparity_png(data: bytes, path: str | Path = "<disparity png>") -> np.ndarray:
    """KITTI uint16 disparity PNG bytes -> (H, W) float32 px, 0 = no measurement."""
    return png_values_to_disparity(decode_disparity_values(data, path))


def decode_disparity_values(data: bytes, path: str | Path = "<disparity png>") -> np.ndarray:
    """KITTI uint16 disparity PNG bytes -> (H, W) uint16 values round(256 d), 0 = no measurement
    (what counting valid pixels needs: no float map)."""
    image = _fast_decode(data, path) if data[_IHDR_KIND] == _GREY16 else None
    if image is None or image.ndim != 2:  # other kinds, or expanded (a tRNS chunk gives grey-alpha)
        image = decode_png(data, path)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise InputError(
            path, f"disparity PNG must be 16-bit grey, got {image.dtype} {image.shape}"
        )
    return image
