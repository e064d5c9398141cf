"""pipeline.io.png's KITTI disparity codec, the one used by the LiDAR stage and the renderer:
value = round(256 d) in uint16, 0 = no measurement, largest disparity 65535 / 256 = 255.996 px."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.io.errors import InputError
from pipeline.io.png import (
    MAX_STORABLE_DISPARITY,
    MIN_STORABLE_DISPARITY,
    check_png_chunks,
    decode_disparity_png,
    decode_disparity_values,
    decode_rgb_png,
    disparity_to_png_values,
    encode_disparity_png,
    encode_uint16_png,
    png_size,
    png_values_to_disparity,
    storable_disparity,
)
from pipeline.io.png import _chunk as png_chunk
from pipeline.testdata import SAMPLE_KITTI_OBJECT

#: The repository's sample data (tests/data): KITTI, KITTI raw and Scene Flow PNGs.
SAMPLE_DATA = SAMPLE_KITTI_OBJECT.parents[1]


def test_constants_are_kittis() -> None:
    assert MAX_STORABLE_DISPARITY == 65535 / 256 == 255.99609375
    assert MIN_STORABLE_DISPARITY == 1 / 512


def test_values_by_hand() -> None:
    disparity = np.array(
        [[0.0, 1.0, 10.123, 255.5, 255.99, 255.996, 255.997, 300.0, -2.0, np.nan, 0.001, 0.003]]
    )
    values = disparity_to_png_values(disparity)
    assert values.dtype == np.uint16
    expected = [[0, 256, round(10.123 * 256), 65408, 65533, 65535, 0, 0, 0, 0, 0, 1]]
    np.testing.assert_array_equal(values, expected)
    np.testing.assert_array_equal(
        storable_disparity(disparity),
        [[False, True, True, True, True, True, False, False, False, False, False, True]],
    )


def test_round_trip_within_half_a_step() -> None:
    rng = np.random.default_rng(4)
    disparity = rng.uniform(MIN_STORABLE_DISPARITY, MAX_STORABLE_DISPARITY, (40, 60))
    disparity[rng.random(disparity.shape) < 0.3] = 0.0  # sparse, as LiDAR maps are
    decoded = png_values_to_disparity(disparity_to_png_values(disparity))
    assert decoded.dtype == np.float32
    np.testing.assert_array_equal(decoded == 0, disparity == 0)
    np.testing.assert_allclose(decoded, disparity, rtol=0, atol=0.5 / 256 + 1e-5)
    # Values already on the 1/256 grid survive exactly, through the PNG bytes too.
    on_grid = png_values_to_disparity(disparity_to_png_values(decoded))
    np.testing.assert_array_equal(on_grid, decoded)
    np.testing.assert_array_equal(decode_disparity_png(encode_disparity_png(decoded)), decoded)


def test_png_bytes_are_kitti_uint16() -> None:
    disparity = np.array([[0.0, 35.0], [17.5, 255.99609375]])
    image = cv2.imdecode(np.frombuffer(encode_disparity_png(disparity), np.uint8), -1)
    assert image.dtype == np.uint16
    np.testing.assert_array_equal(image, [[0, 8960], [4480, 65535]])


@pytest.mark.parametrize("bad", [-0.5, 256.0, np.nan])
def test_encoder_refuses_what_it_cannot_store(bad: float) -> None:
    with pytest.raises(ValueError, match="cannot be stored"):
        encode_disparity_png(np.array([[1.0, bad]]))


@pytest.mark.parametrize("shape", [(1, 1), (3, 7), (375, 1242)])
def test_our_uint16_png_writer_decodes_exactly_with_libpng(shape: tuple[int, int]) -> None:
    """The hand-assembled PNG (ISA-L deflate) is a valid 16-bit grey PNG: libpng (through OpenCV)
    and our chunk check read back every value, the full uint16 range included."""
    rng = np.random.default_rng(7)
    values = rng.integers(0, 65536, shape, dtype=np.uint16)
    values[rng.random(shape) < 0.9] = 0
    values.flat[0] = 65535
    data = encode_uint16_png(values)
    check_png_chunks(data, "written")
    assert png_size(data, "written") == (shape[1], shape[0])
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), -1), values)
    with pytest.raises(ValueError, match="uint16"):
        encode_uint16_png(values.astype(np.int32))


def test_fast_decodes_equal_opencvs() -> None:
    """decode_rgb_png (imagecodecs' libpng for 8-bit RGB) and the 16-bit grey fast path give
    OpenCV's arrays; other kinds (grey, RGBA, 16-bit colour) go through OpenCV's IMREAD_COLOR."""
    images = sorted(SAMPLE_DATA.rglob("*.png"))
    assert len(images) >= 6
    for path in images:
        data = path.read_bytes()
        expected = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(decode_rgb_png(data, path), expected, err_msg=str(path))
    rng = np.random.default_rng(0)
    for array in (rng.integers(0, 256, (9, 13), dtype=np.uint8),
                  rng.integers(0, 256, (9, 13, 4), dtype=np.uint8),
                  rng.integers(0, 65536, (9, 13, 3), dtype=np.uint16)):  # fmt: skip
        data = cv2.imencode(".png", array)[1].tobytes()
        expected = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(decode_rgb_png(data, "made.png"), expected)
        # A tRNS chunk (after IHDR) makes libpng expand RGB to RGBA: OpenCV's path then.
        if array.ndim == 2 or array.shape[2] == 3:
            transparent = png_chunk(b"tRNS", bytes(6 if array.ndim == 3 else 2))
            with_alpha = data[:33] + transparent + data[33:]
            expected = cv2.imdecode(np.frombuffer(with_alpha, np.uint8), cv2.IMREAD_COLOR)
            np.testing.assert_array_equal(decode_rgb_png(with_alpha, "t.png"), expected[..., ::-1])
    values = rng.integers(0, 65536, (40, 57), dtype=np.uint16)
    values[rng.random(values.shape) < 0.7] = 0
    ours = encode_uint16_png(values)
    with_alpha = ours[:33] + png_chunk(b"tRNS", bytes(2)) + ours[33:]
    for data in (ours, cv2.imencode(".png", values)[1].tobytes(), with_alpha):
        np.testing.assert_array_equal(decode_disparity_values(data, "map.png"), values)


@pytest.mark.parametrize("cut", ["half", "flipped"])
def test_fast_decodes_name_the_file_of_a_corrupt_png(cut: str) -> None:
    image = (SAMPLE_DATA / "kitti/object/training/image_2/000000.png").read_bytes()
    grey = encode_uint16_png(np.arange(4000, dtype=np.uint16).reshape(40, 100))
    for decode, good in ((decode_rgb_png, image), (decode_disparity_values, grey)):
        bad = bytearray(good)
        if cut == "half":
            del bad[len(bad) // 2 :]
        else:
            bad[len(bad) // 2] ^= 0xFF
        with pytest.raises(InputError, match="broken.png"):
            decode(bytes(bad), "broken.png")
