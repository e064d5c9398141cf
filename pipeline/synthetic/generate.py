"""The synthetic KITTI generator: one frame from (seed, index), and a whole dataset on disk.

Each frame draws from its own generator, seeded by (seed, FRAME_STREAM, index), so a frame does
not depend on how many frames are made; the train / val split draws from (seed, SPLIT_STREAM).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.geometry.calibration import Calibration
from pipeline.io.calib import format_calibration
from pipeline.io.labels import ObjectLabels
from pipeline.io.png import disparity_to_png_values
from pipeline.synthetic.annotate import object_labels
from pipeline.synthetic.calibrations import (
    KITTI_IMAGE_SIZE_FRAMES,
    KITTI_IMAGE_SIZES,
    calibration_for_size,
    scaled_calibration,
    scaled_size,
)
from pipeline.synthetic.lidar import lidar_scan
from pipeline.synthetic.render import dense_disparity, render_view
from pipeline.synthetic.scene import Scene, sample_scene
from pipeline.synthetic.writer import (
    FrameFiles,
    encode_png,
    encode_rgb_png,
    encode_velodyne,
    split_frames,
    stale_frames,
    write_frame,
    write_image_sets,
)

#: Second entries of the seed sequences of frames and of the split (keeps their streams apart).
FRAME_STREAM = 0
SPLIT_STREAM = 1


@dataclass(frozen=True, eq=False)
class SyntheticFrame:
    """One generated frame in memory."""

    calib: Calibration
    scene: Scene
    left: np.ndarray  # (H, W, 3) uint8 RGB, image 2
    right: np.ndarray  # (H, W, 3) uint8 RGB, image 3
    disparity: np.ndarray  # (H, W) float32 px, exact disparity of the left view, 0 = sky
    velodyne: np.ndarray  # (N, 4) float32 (x, y, z m velodyne, reflectance in [0, 1])
    labels: ObjectLabels  # label_2 objects, DontCare rows included

    def encode(self) -> FrameFiles:
        """The frame's six KITTI files."""
        return FrameFiles(
            left_png=encode_rgb_png(self.left),
            right_png=encode_rgb_png(self.right),
            velodyne_bin=encode_velodyne(self.velodyne),
            calib_txt=format_calibration(self.calib),
            label_txt=self.labels.to_text(),
            disparity_png=encode_png(disparity_to_png_values(self.disparity)),
        )


@dataclass(frozen=True)
class SyntheticSummary:
    """What generate_synthetic_kitti wrote."""

    root: Path
    frames: int
    train_frames: int
    val_frames: int
    objects_per_class: dict[str, int]  # label rows by type, DontCare included
    seconds: float  # wall time of the whole run

    @property
    def seconds_per_frame(self) -> float:
        """Mean wall time per frame, s."""
        return self.seconds / max(self.frames, 1)


def _check_seed(seed: int) -> None:
    """Seeds are non-negative integers (numpy's SeedSequence takes no others)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")


def render_frame(
    seed: int, index: int, lidar_noise_std_m: float = 0.0, scale: float = 1.0
) -> SyntheticFrame:
    """Frame index of the dataset of this seed: scene, both views, disparity, LiDAR, labels.

    scale renders the same scene with the same cameras at scale times KITTI's resolution (the
    calibration scaled with it: calibrations.scaled_calibration); scene and LiDAR do not change.
    """
    _check_seed(seed)
    if index < 0:
        raise ValueError(f"frame index must be >= 0, got {index}")
    scene_seed, noise_seed = np.random.SeedSequence([seed, FRAME_STREAM, index]).spawn(2)
    rng = np.random.default_rng(scene_seed)
    weights = np.array(KITTI_IMAGE_SIZE_FRAMES, dtype=np.float64)
    width, height = KITTI_IMAGE_SIZES[rng.choice(len(KITTI_IMAGE_SIZES), p=weights / weights.sum())]
    full_resolution = calibration_for_size(width, height)
    scene = sample_scene(rng, full_resolution, width)
    calib = full_resolution
    if scale != 1.0:
        calib = scaled_calibration(full_resolution, scale)
        width, height = scaled_size(width, height, scale)
    left = render_view(scene, calib.P2, width, height)
    right = render_view(scene, calib.P3, width, height)
    velodyne = lidar_scan(scene, calib, lidar_noise_std_m, np.random.default_rng(noise_seed))
    return SyntheticFrame(
        calib=calib,
        scene=scene,
        left=left.image,
        right=right.image,
        disparity=dense_disparity(calib, left),
        velodyne=velodyne,
        labels=object_labels(scene, calib, left.surface, left.alone),
    )


#: Frames a worker process renders per task: enough to hide the hand-over, few enough to keep
#: both workers busy to the end of a small set.
FRAMES_PER_TASK = 4


def encoded_frame(
    seed: int, index: int, lidar_noise_std_m: float, scale: float
) -> tuple[FrameFiles, tuple[str, ...]]:
    """render_frame's frame as its files, and its label types (what a worker sends back)."""
    frame = render_frame(seed, index, lidar_noise_std_m, scale)
    return frame.encode(), frame.labels.type


def _encoded_frames(
    seed: int, num_frames: int, lidar_noise_std_m: float, scale: float, workers: int
) -> Iterator[tuple[FrameFiles, tuple[str, ...]]]:
    """encoded_frame of every index, in index order; rendered by `workers` processes when more
    than one (frames depend on (seed, index) alone, so the bytes do not change)."""
    arguments = ([seed] * num_frames, range(num_frames), [lidar_noise_std_m] * num_frames,
                 [scale] * num_frames)  # fmt: skip
    if workers <= 1:
        yield from map(encoded_frame, *arguments)
        return
    with ProcessPoolExecutor(workers) as pool:
        yield from pool.map(encoded_frame, *arguments, chunksize=FRAMES_PER_TASK)


def generate_synthetic_kitti(
    root: Path,
    num_frames: int = 32,
    seed: int = 0,
    val_fraction: float = 0.25,
    progress: bool = True,
    *,
    lidar_noise_std_m: float = 0.0,
    scale: float = 1.0,
    workers: int = 1,
) -> SyntheticSummary:
    """Write num_frames synthetic frames in the KITTI 3D object layout under root (see
    pipeline.synthetic.writer) and the ImageSets split, rendered by `workers` processes; same
    arguments (whatever the workers) -> identical bytes.

    Existing frames are overwritten; a root holding frames numbered num_frames or more (an
    earlier, longer run) is refused, so the folder never mixes two runs.
    """
    _check_seed(seed)
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1], got {val_fraction}")
    if lidar_noise_std_m < 0:
        raise ValueError(f"lidar_noise_std_m must be >= 0, got {lidar_noise_std_m}")
    root = Path(root)
    stale = stale_frames(root, num_frames)
    if stale:
        raise ValueError(f"{root} already holds frames beyond {num_frames}, e.g. {stale[0]}")
    start = time.perf_counter()
    counts: Counter[str] = Counter()
    frames = _encoded_frames(seed, num_frames, lidar_noise_std_m, scale, workers)
    for index, (files, types) in enumerate(
        tqdm(frames, total=num_frames, desc="synthetic KITTI", unit="frame", disable=not progress)
    ):
        counts.update(types)
        write_frame(root, index, files)
    split_rng = np.random.default_rng(np.random.SeedSequence([seed, SPLIT_STREAM]))
    train, val = split_frames(num_frames, val_fraction, split_rng)
    write_image_sets(root, train, val)
    return SyntheticSummary(
        root=root,
        frames=num_frames,
        train_frames=len(train),
        val_frames=len(val),
        objects_per_class=dict(sorted(counts.items())),
        seconds=time.perf_counter() - start,
    )
