"""The KITTI raw recordings (synced drives) on disk: calibration per date, frames per drive.

    DATA/<date>/calib_cam_to_cam.txt      S_rect_0k, R_rect_0k, P_rect_0k (k = 0..3), K_, D_, ...
    DATA/<date>/calib_velo_to_cam.txt     R: (9, row-major) and T: (3) velodyne -> camera 0, m
    DATA/<date>/calib_imu_to_velo.txt     R: and T: IMU -> velodyne, m
    DATA/<date>/<date>_drive_<NNNN>_sync/image_02/data/<10 digits>.png   left colour (or .jpg)
    DATA/<date>/<date>_drive_<NNNN>_sync/image_03/data/<10 digits>.png   right colour (or .jpg)
    DATA/<date>/<date>_drive_<NNNN>_sync/velodyne_points/data/<10 digits>.bin

Every drive of a date shares that date's calibration. It maps onto the object layout's keys
exactly: P0..P3 = P_rect_00..03, R0_rect = R_rect_00, Tr_velo_to_cam = [R | T] of
calib_velo_to_cam, Tr_imu_to_velo = [R | T] of calib_imu_to_velo, so every later stage runs
unchanged. Images must have the size S_rect_02 gives. Raw frames have no labels and no dense
ground truth. Frame ids are "<drive folder>_<10 digits>", e.g.
2011_09_26_drive_0002_sync_0000000069; frames are chosen by split lists (pipeline.io.splits) or,
without one, every frame found is taken with split "raw".
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.geometry.calibration import Calibration
from pipeline.io.errors import InputError, read_input_text
from pipeline.io.frame import Frame, frame_from_pair
from pipeline.io.images import read_stereo_pair
from pipeline.io.labels import ObjectLabels
from pipeline.io.refs import KITTI_RAW, FrameRef
from pipeline.io.velodyne import read_velodyne

CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"
IMU_TO_VELO = "calib_imu_to_velo.txt"
LEFT_FOLDER, RIGHT_FOLDER, VELODYNE_FOLDER, DATA_FOLDER = (
    "image_02",
    "image_03",
    "velodyne_points",
    "data",
)
FRAME_DIGITS = 10
#: Image file suffixes, in order of preference (KITTI's own, then monodepth's conversion).
IMAGE_SUFFIXES = (".png", ".jpg")
#: Split name of frames taken without a split list.
UNLISTED_SPLIT = "raw"
DATE_PATTERN = re.compile(r"\A\d{4}_\d{2}_\d{2}\Z")
DRIVE_PATTERN = re.compile(r"\A(\d{4}_\d{2}_\d{2})_drive_\d{4}_sync\Z")
#: calib_cam_to_cam.txt key -> the Calibration matrix it becomes.
CAM_TO_CAM_KEYS = {"P_rect_00": "P0", "P_rect_01": "P1", "P_rect_02": "P2", "P_rect_03": "P3"}
RECTIFICATION_KEY = "R_rect_00"
LEFT_SIZE_KEY = "S_rect_02"
#: A rotation read from 7-digit text is orthonormal to about 1e-6; this much is a wrong matrix.
ROTATION_TOLERANCE = 1e-4


@dataclass(frozen=True, order=True)
class RawFrameKey:
    """One raw frame: recording date, drive folder and frame number."""

    date: str  # "2011_09_26"
    drive: str  # "2011_09_26_drive_0002_sync"
    index: int  # frame number, the file stem as an integer

    @property
    def stem(self) -> str:
        """The frame's file stem: "0000000069"."""
        return f"{self.index:0{FRAME_DIGITS}d}"

    @property
    def frame_id(self) -> str:
        """The unique, file-safe id: "2011_09_26_drive_0002_sync_0000000069"."""
        return f"{self.drive}_{self.stem}"

    @property
    def name(self) -> str:
        """As the split lists and the summary name it: "2011_09_26/2011_09_26_drive_0002_sync
        0000000069"."""
        return f"{self.date}/{self.drive} {self.stem}"

    def relative(self, folder: str, suffix: str) -> str:
        """The path of one of its files relative to the dataset root."""
        return f"{self.date}/{self.drive}/{folder}/{DATA_FOLDER}/{self.stem}{suffix}"


def check_drive(date: str, drive: str, where: str | Path, line: int | None = None) -> None:
    """InputError unless date is YYYY_MM_DD and drive is <date>_drive_NNNN_sync."""
    match = DRIVE_PATTERN.match(drive)
    if not DATE_PATTERN.match(date) or match is None or match.group(1) != date:
        raise InputError(where, f"{date}/{drive} is not '<date>/<date>_drive_NNNN_sync'", line)


def image_file(root: Path, key: RawFrameKey, folder: str) -> str:
    """The frame's image in folder, relative to root: the .png, or the .jpg when only that is on
    disk (lists made for monodepth name .jpg files; KITTI ships .png)."""
    for suffix in IMAGE_SUFFIXES:
        relative = key.relative(folder, suffix)
        if (root / relative).is_file():
            return relative
    return key.relative(folder, IMAGE_SUFFIXES[0])


def raw_frame_ref(root: Path, key: RawFrameKey, split: str) -> FrameRef:
    """The FrameRef of one raw frame (its files need not exist)."""
    files = (
        ("left", image_file(root, key, LEFT_FOLDER)),
        ("right", image_file(root, key, RIGHT_FOLDER)),
        ("velodyne", key.relative(VELODYNE_FOLDER, ".bin")),
        *((role, f"{key.date}/{name}") for role, name in (
            ("cam_to_cam", CAM_TO_CAM), ("velo_to_cam", VELO_TO_CAM), ("imu_to_velo", IMU_TO_VELO)
        )),
    )  # fmt: skip
    return FrameRef(
        root=root,
        subset=f"{key.date}/{key.drive}",
        frame_id=key.frame_id,
        split=split,
        dataset=KITTI_RAW,
        files=files,
        location=f"{key.date}/{key.drive}/{key.stem}",
    )


def find_raw_frames(root: str | Path) -> list[RawFrameKey]:
    """Every raw frame with a left image under root, sorted; InputError when there is none."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "dataset folder does not exist")
    keys = []
    for suffix in IMAGE_SUFFIXES:
        pattern = f"*/*_drive_*_sync/{LEFT_FOLDER}/{DATA_FOLDER}/{'[0-9]' * FRAME_DIGITS}{suffix}"
        for path in root.glob(pattern):
            drive_dir = path.parents[2]
            date = drive_dir.parent.name
            if DATE_PATTERN.match(date) and DRIVE_PATTERN.match(drive_dir.name):
                keys.append(RawFrameKey(date, drive_dir.name, int(path.stem)))
    keys = sorted(set(keys))
    if not keys:
        raise InputError(root, "no raw frames: expected <date>/<drive>_sync/image_02/data/*.png")
    return keys


def discover_raw(root: str | Path) -> list[FrameRef]:
    """Every raw frame under root with split "raw", sorted (split lists: pipeline.io.splits)."""
    return [raw_frame_ref(Path(root), key, UNLISTED_SPLIT) for key in find_raw_frames(root)]


def parse_key_values(text: str, path: str | Path, wanted: dict[str, int]) -> dict[str, np.ndarray]:
    """`KEY: numbers` lines -> {key: (n,) float64} for each wanted key (key -> count n).

    Other keys (calib_time, K_00, ...) are skipped; InputError names the file, line and key of a
    wanted key that is missing, has the wrong count, or holds a non-number or non-finite value.
    """
    values: dict[str, np.ndarray] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        key, sep, rest = raw.partition(":")
        key = key.strip()
        if not sep or key not in wanted:
            continue
        try:
            numbers = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(path, f"{key} holds a value that is not a number", number) from None
        if numbers.size != wanted[key]:
            raise InputError(
                path, f"{key} has {numbers.size} numbers, expected {wanted[key]}", number
            )
        if not np.all(np.isfinite(numbers)):
            raise InputError(path, f"{key} holds a non-finite number", number)
        values[key] = numbers
    missing = [key for key in wanted if key not in values]
    if missing:
        raise InputError(path, f"missing calibration key(s): {', '.join(missing)}")
    return values


def _rigid(path: Path) -> np.ndarray:
    """A calib_*_to_*.txt file of R: and T: lines -> the (3, 4) float64 transform [R | T], m."""
    values = parse_key_values(read_input_text(path, "calibration file"), path, {"R": 9, "T": 3})
    rotation = values["R"].reshape(3, 3)
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=ROTATION_TOLERANCE) or not (
        abs(np.linalg.det(rotation) - 1) < ROTATION_TOLERANCE
    ):
        raise InputError(path, "R is not a rotation (not orthonormal with determinant 1)")
    return np.concatenate([rotation, values["T"].reshape(3, 1)], axis=1)


def read_raw_calibration(date_dir: Path) -> tuple[Calibration, tuple[int, int]]:
    """A date folder's three calibration files -> (Calibration, left image size (W, H) px from
    S_rect_02); InputError names the file and key at fault."""
    cam_path = date_dir / CAM_TO_CAM
    wanted = {**dict.fromkeys(CAM_TO_CAM_KEYS, 12), RECTIFICATION_KEY: 9, LEFT_SIZE_KEY: 2}
    cam = parse_key_values(read_input_text(cam_path, "calibration file"), cam_path, wanted)
    calib = Calibration(
        **{name: cam[key].reshape(3, 4) for key, name in CAM_TO_CAM_KEYS.items()},
        R0_rect=cam[RECTIFICATION_KEY].reshape(3, 3),
        Tr_velo_to_cam=_rigid(date_dir / VELO_TO_CAM),
        Tr_imu_to_velo=_rigid(date_dir / IMU_TO_VELO),
    )
    problem = calib.rectified_pair_problem()
    if problem is not None:
        raise InputError(cam_path, f"P_rect_02 / P_rect_03: {problem}")
    width, height = cam[LEFT_SIZE_KEY]
    if width != round(width) or height != round(height) or width < 1 or height < 1:
        raise InputError(cam_path, f"{LEFT_SIZE_KEY} {width} {height} is not an image size")
    return calib, (int(width), int(height))


def read_raw_frame(
    ref: FrameRef, allow_missing_right: bool = False, decode_images: bool = False
) -> Frame:
    """Read and validate one raw frame; InputError names the file at fault."""
    left_path = ref.file("left")
    pair = read_stereo_pair(left_path, ref.file("right"), allow_missing_right, decode_images)
    width, height = pair[2:]
    calib, size = read_raw_calibration(ref.file("cam_to_cam").parent)
    if size != (width, height):
        raise InputError(
            left_path,
            f"image is {width}x{height}, but {LEFT_SIZE_KEY} of {CAM_TO_CAM} says "
            f"{size[0]}x{size[1]}",
        )
    return frame_from_pair(
        ref,
        pair,
        calib=calib,
        velodyne=read_velodyne(ref.file("velodyne")),
        labels=ObjectLabels.empty(),
        has_labels=False,
        dataset=KITTI_RAW,
    )
