"""Samples: one FrameRow (data.rows) -> the crop the network trains on, its anchors re-indexed.

A sample (model.data.batch keys without the batch axis; numpy arrays; H x W px the output size):
- train: a crop of crop_height x crop_width at offsets (du, dv) px, multiples of the stride s,
  drawn uniformly from those keeping the crop inside the image, by a generator seeded with
  (seed, epoch, file, row group, row): the same crops for any world_size or num_workers. With
  probability TrainConfig.object_crop_fraction (when the frame has header targets) only from the
  offsets whose crop holds the centre of one target drawn at random, so that such crops always
  teach the detector something (draw_crop_offset).
- eval (train=False; crop=None follows train): the full image at (0, 0), padded to a multiple
  of PAD_MULTIPLE (and of s). An image smaller than the crop is padded as well.
- disparity target: the row's LiDAR or dense truth, by model.data.rows.uses_dense_truth.
- padding (bottom and right only): images 0 after normalisation (the mean colour), disparity 0
  (no target), anchor labels -1 (ignored); P2 and P3 are unchanged by it.
- anchors: stored targets live on the full image's grid (T, D, Hs, Ws); voxel (k, j, i) becomes
  (k, j - dv/s, i - du/s) in the crop's grid (T, D, H/s, W/s) and anchors falling out are dropped
  (stages.rpn_targets). Deltas are crop invariant (boxes shift with their anchors).
- header targets: objects of a template class (anchors.templates object_type), in the volume, of
  difficulty 0..2, whose uvd_center lies inside the visible part of the crop (pixel centres at
  integers, so columns du - 0.5 <= u < du + w - 0.5). Their boxes are not clipped to the crop.
- cut objects: a positive anchor inside the crop whose object is not a header target of the crop
  (its centre is outside) is turned into an ignored anchor: half of the object or more is outside,
  and a positive without a header target would teach the RPN what the header cannot match.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from model.config import TrainConfig
from model.data.batch import IGNORED, IMAGE_MEAN, IMAGE_STD, POSITIVE
from model.data.rows import FrameRow, uses_dense_truth
from pipeline.config import PipelineConfig
from pipeline.geometry.anchors import AnchorIndex
from pipeline.geometry.uvd import pad_disparity
from pipeline.io.png import decode_disparity_png, decode_rgb_png

#: Full (eval) images are padded at the bottom and right to a multiple of this, px (PSMNet
#: downsamples four times by two).
PAD_MULTIPLE = 16
#: Devkit difficulty levels of header targets (easy, moderate, hard; -1 is none).
TARGET_DIFFICULTIES = (0, 1, 2)
#: Streams of the seeded generators: the epoch's unit order (model.data.dataset) and the crops.
SHUFFLE_STREAM, CROP_STREAM = 0, 1
#: 8-bit image range, for scaling to [0, 1] before normalising.
PIXEL_MAX = 255.0
#: Continuous extent of pixel p (centre at integer p): [p - PIXEL_HALF, p + PIXEL_HALF).
PIXEL_HALF = 0.5

_SCALE = (1.0 / (PIXEL_MAX * np.asarray(IMAGE_STD, dtype=np.float32))).astype(np.float32)
_BIAS = -np.asarray(IMAGE_MEAN, dtype=np.float32) / np.asarray(IMAGE_STD, dtype=np.float32)


def _image(png: bytes, where: str, offset: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """Colour PNG -> (3, H, W) float32 normalised RGB of the crop at offset (du, dv) px, zeros
    where the crop leaves the image."""
    du, dv = offset
    region = decode_rgb_png(png, where)[dv : dv + size[0], du : du + size[1]]
    out = np.zeros((3, *size), dtype=np.float32)
    h, w = region.shape[:2]
    # One colour plane at a time, written in place: normalising the interleaved crop and
    # transposing it took 4.7 ms a full-preset crop, this 0.3 ms (the same float32 values).
    for channel in range(out.shape[0]):
        plane = out[channel, :h, :w]
        np.multiply(region[..., channel], _SCALE[channel], out=plane)
        plane += _BIAS[channel]
    return out


def crop_anchor_labels(
    row: FrameRow, offset: tuple[int, int], size: tuple[int, int], stride: int, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The crop's anchors at offset (du, dv) px, size (H, W) px, offsets and size multiples of
    stride px; keep (P,) bool: positives whose object is a header target of the crop.

    Returns labels (T, D, H/s, W/s) int8 (1, 0, -1; level 0 and cells off the full grid -1),
    index (P',) int64 the positives in the crop's grid (sorted), and taken (P,) bool: which stored
    positives those are (inside the crop and kept; the others inside are ignored). The flat
    indices are re-indexed by pipeline.geometry.anchors.AnchorIndex, which owns their layout.
    """
    full = AnchorIndex(row.anchor_grid, stride)
    crop = full.crop(size)
    _, _, rows, cols = full.shape
    dj, di = offset[1] // stride, offset[0] // stride
    labels = np.zeros(crop.shape, dtype=np.int8)
    labels[:, :, max(rows - dj, 0) :, :] = IGNORED
    labels[:, :, :, max(cols - di, 0) :] = IGNORED
    labels[:, 0] = IGNORED
    flat = labels.reshape(-1)
    ignore, inside = full.reindex_for_crop(row.ignore_index, offset, size)
    flat[ignore[inside]] = IGNORED
    index, inside = full.reindex_for_crop(row.pos_index, offset, size)
    taken = inside & keep
    flat[index[inside & ~keep]] = IGNORED
    flat[index[taken]] = POSITIVE
    return labels, index[taken], taken


def header_targets(
    row: FrameRow, config: PipelineConfig, offset: tuple[int, int], size: tuple[int, int]
) -> np.ndarray:
    """(N,) bool: the row's header targets for the crop at offset (du, dv) px of size (H, W) px
    (the module docstring's rule; eval's (0, 0) full-size crop takes every one of the image)."""
    classes = {template.object_type for template in config.anchors.templates}
    low = np.asarray(offset, dtype=np.float64) - PIXEL_HALF
    visible = np.minimum(np.asarray(size[::-1]), [row.width - offset[0], row.height - offset[1]])
    centre = row.uvd_center[:, :2]
    with np.errstate(invalid="ignore"):
        inside = ((centre >= low) & (centre < low + visible)).all(axis=1)
    of_class = np.array([name in classes for name in row.object_type], dtype=bool)
    return of_class & row.in_volume & np.isin(row.difficulty, TARGET_DIFFICULTIES) & inside


def draw_crop_offset(
    row: FrameRow,
    config: TrainConfig,
    pipeline: PipelineConfig,
    epoch: int,
    sample: Sequence[int],
) -> tuple[int, int]:
    """(du, dv) px of a row's training crop (config's crop size, multiples of pipeline's stride),
    seeded by (seed, epoch, file, row group, row) = sample; object-centred with probability
    config.object_crop_fraction when the row has header targets (the module docstring's rule)."""
    rng = np.random.default_rng([config.seed, epoch, CROP_STREAM, *map(int, sample)])
    s = pipeline.grid.stride  # offsets 0, s, 2s, ... keeping the crop inside (0 when it cannot)
    size = (config.crop_height, config.crop_width)
    last = [max(extent - crop, 0) // s for extent, crop in
            zip((row.height, row.width), size, strict=True)]  # fmt: skip
    low, high = [0, 0], last
    # Only an object-centred crop looks at the targets (and draws from rng for it): with the
    # fraction 0 the crops are the plain uniform ones, as they were before the option existed.
    targets = (
        np.flatnonzero(header_targets(row, pipeline, (0, 0), (row.height, row.width)))
        if config.object_crop_fraction > 0
        else ()
    )
    if len(targets) and rng.random() < config.object_crop_fraction:
        # Offsets holding the centre c of a random target: du - 1/2 <= c < du + W - 1/2.
        centre = row.uvd_center[targets[rng.integers(len(targets))], [1, 0]]
        low = [max(0, math.floor((c + 0.5 - crop) / s) + 1) for c, crop in
               zip(centre, size, strict=True)]  # fmt: skip
        high = [min(top, math.floor((c + 0.5) / s)) for c, top in zip(centre, last, strict=True)]
        low = [min(a, b) for a, b in zip(low, high, strict=True)]
    du = s * int(rng.integers(low[1], high[1] + 1))  # u first, then v, as uniform crops drew
    dv = s * int(rng.integers(low[0], high[0] + 1))
    return du, dv


def make_sample(
    row: FrameRow,
    config: PipelineConfig,
    offset: tuple[int, int],
    size: tuple[int, int],
    where: str = "<shard>",
    disparity_target: str = "auto",
) -> dict[str, Any]:
    """A row -> the sample of its crop at offset (du, dv) px (multiples of the grid stride) and size
    (H, W) px (multiples of it too): model.data.batch's keys without B, numpy arrays. "disparity"
    (H, W) px is the row's LiDAR or dense truth as disparity_target chooses (uses_dense_truth);
    ValueError when that is dense truth the row lacks or was read without."""
    stride = config.grid.stride
    if any(x % stride for x in (*offset, *size)) or min(offset) < 0:
        raise ValueError(f"crop offset {offset} and size {size} must be multiples of {stride} >= 0")
    if row.right_png is None:
        raise ValueError(f"{where}: frame {row.frame_id} has no right image to train on")
    du, dv = offset
    png = row.disparity_png
    if uses_dense_truth(row.dataset, row.num_lidar_pixels, row.has_dense, disparity_target):
        if row.disparity_dense_png is None:
            why = ("was read without it (read_row_group's disparity_target)" if row.has_dense
                   else "has none (disparity_dense_png is null)")  # fmt: skip
            raise ValueError(f"{where}: frame {row.frame_id} trains on dense ground truth "
                             f"(disparity_target={disparity_target}) but {why}")  # fmt: skip
        png = row.disparity_dense_png
    disparity = np.zeros(size, dtype=np.float32)
    region = decode_disparity_png(png, where)[dv : dv + size[0], du : du + size[1]]
    disparity[: region.shape[0], : region.shape[1]] = region
    targets = header_targets(row, config, offset, size)
    labels, index, taken = crop_anchor_labels(row, offset, size, stride, targets[row.pos_object])
    shift = np.array([du, dv, 0.0, du, dv, 0.0])
    boxes = np.concatenate([row.uvd_min, row.uvd_max], axis=1)[targets]
    boxes = pad_disparity(boxes, config.grid.disparity_stride) - shift
    move = np.array([[1.0, 0.0, -du], [0.0, 1.0, -dv], [0.0, 0.0, 1.0]])
    return {
        "left": _image(row.left_png, where, offset, size),
        "right": _image(row.right_png, where, offset, size),
        "disparity": disparity,
        "anchor_labels": labels,
        "anchor_pos_index": index,
        "anchor_pos_delta": row.pos_delta[taken].astype(np.float32),
        "objects_box": boxes.astype(np.float32),
        "objects_center": (row.uvd_center[targets] - shift[:3]).astype(np.float32),
        "objects_size": row.dimensions[targets].astype(np.float32),
        "objects_yaw": row.rotation_y[targets].astype(np.float32),
        "objects_valid": np.ones(int(targets.sum()), dtype=bool),
        "P2": move @ row.P2,
        "P3": move @ row.P3,
        "crop_offset": np.array(offset, dtype=np.int64),
        "frame_id": row.frame_id,
    }


def whole_frame_sample(
    row: FrameRow, pipeline_config: PipelineConfig, multiple: int
) -> dict[str, Any]:
    """A frame's sample for prediction and held-out scoring: the whole image, padded right and
    below (make_sample's padding) to a multiple of `multiple` px, the network's input multiple."""
    size = tuple(-(-n // multiple) * multiple for n in (row.height, row.width))
    return make_sample(row, pipeline_config, (0, 0), size, str(row.frame_id))
