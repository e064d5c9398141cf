"""Virtual KITTI 2 as its three archives unpack, side by side under DATA:

    vkitti_2.0.3_rgb/<Scene>/<variation>/frames/rgb/Camera_0|Camera_1/rgb_NNNNN.jpg
    vkitti_2.0.3_depth/<Scene>/<variation>/frames/depth/Camera_0/depth_NNNNN.png
    vkitti_2.0.3_textgt/<Scene>/<variation>/{intrinsic,extrinsic,pose,bbox,info}.txt

The text ground truth files are space-separated tables with a header row (the column names are
checked):

    intrinsic.txt  frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]             (fu, fv, cu, cv px)
    extrinsic.txt  frame cameraID r1,1 r1,2 r1,3 t1 ... r3,3 t3 0 0 0 1   (world -> camera, m)
    pose.txt       frame cameraID trackID alpha width height length world_space_X.. camera_space_X
                   camera_space_Y camera_space_Z rotation_camera_space_y ..  (KITTI-like: the
                   bottom-face centre in camera coordinates, m; yaw about camera y, rad)
    bbox.txt       frame cameraID trackID left right top bottom number_pixels truncation_ratio
                   occupancy_ratio isMoving   (px; ratios in [0, 1]; occupancy = visible share)
    info.txt       trackID label model color

Per frame: rect is Camera_0's frame; P2 = K_0 [I | 0] and P3 = K_1 [I | t], t the translation of
E_1 inv(E_0) (Camera_1 is a pure translation of Camera_0, about 0.532725 m along +x: a rotation
of more than PAIR_ROTATION_TOLERANCE_RAD between them is refused). The depth PNG (uint16 cm,
65535 = sky, beyond 655.35 m) gives the dense ground truth d = fu * baseline / depth, sky stored
as invalid. Cars (pose.txt rows of Camera_0 joined with bbox.txt and info.txt by trackID) become
KITTI objects: type = info label, dimensions (h, w, l) = (height, width, length), location =
camera_space_X/Y/Z, rotation_y = rotation_camera_space_y, alpha as given, bbox = (left, top,
right, bottom), truncated = truncation_ratio, occluded from occupancy_ratio (0 when at least
FULLY_VISIBLE_SHARE, 1 when at least PARTLY_VISIBLE_SHARE, else 2: the levels the synthetic
generator uses). JPEG bytes are kept as they are. There is no LiDAR.

Splits are the variations (clone, 15-deg-left, fog, ...); frame ids are
"<Scene>_<variation>_<NNNNN>", e.g. Scene01_15-deg-left_00042.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.geometry.boxes3d import wrap_angle
from pipeline.geometry.calibration import Calibration
from pipeline.io.camera import PAIR_ONLY_MISSING, intrinsic_matrix
from pipeline.io.dense import encode_dense_disparity
from pipeline.io.errors import InputError, read_input_bytes, read_input_text
from pipeline.io.frame import Frame, frame_from_pair
from pipeline.io.images import read_stereo_pair
from pipeline.io.labels import KITTI_TYPES, ObjectLabels
from pipeline.io.png import decode_png
from pipeline.io.refs import VKITTI2, FrameRef
from pipeline.io.velodyne import no_scan

RGB_PATTERN = "vkitti_2.*_rgb"
LEFT_CAMERA, RIGHT_CAMERA = 0, 1
CAMERA_FOLDER = "Camera_{}"
FRAME_DIGITS = 5
TABLES = ("intrinsic", "extrinsic", "pose", "bbox", "info")
#: Headers of the tables whose columns are read by name (checked exactly); intrinsic.txt and
#: extrinsic.txt are read by position (their first names and column count are checked).
POSE_HEADER = (
    "frame cameraID trackID alpha width height length world_space_X world_space_Y world_space_Z "
    "rotation_world_space_y rotation_world_space_x rotation_world_space_z camera_space_X "
    "camera_space_Y camera_space_Z rotation_camera_space_y rotation_camera_space_x "
    "rotation_camera_space_z"
)
BBOX_HEADER = (
    "frame cameraID trackID left right top bottom number_pixels truncation_ratio "
    "occupancy_ratio isMoving"
)
INFO_HEADER = "trackID label model color"
INTRINSIC_COLUMNS = 6  # frame cameraID fu fv cu cv
EXTRINSIC_COLUMNS = 18  # frame cameraID and a row-major 4x4 matrix
#: Depth PNG: centimetres, and the value of the sky (no ground truth).
DEPTH_UNITS_PER_M = 100.0
SKY_DEPTH_VALUE = 65535
#: Largest rotation between the two cameras accepted as a rectified pair (7-digit text gives
#: about 1e-6 rad of noise), rad.
PAIR_ROTATION_TOLERANCE_RAD = 1e-4
#: occupancy_ratio (visible share of the object) thresholds of KITTI occlusion levels 0 and 1.
FULLY_VISIBLE_SHARE = 0.8
PARTLY_VISIBLE_SHARE = 0.4
_FRAME_FILE = re.compile(r"\Argb_(\d+)\.jpg\Z")


@dataclass(frozen=True)
class Roots:
    """The three archive folders of one Virtual KITTI 2 version under DATA."""

    rgb: Path
    depth: Path
    textgt: Path


def find_roots(root: Path) -> Roots:
    """DATA -> its vkitti_2.<version>_{rgb,depth,textgt} folders; InputError when absent."""
    if not root.is_dir():
        raise InputError(root, "dataset folder does not exist")
    rgb = sorted(p for p in root.glob(RGB_PATTERN) if p.is_dir())
    if len(rgb) != 1:
        raise InputError(root, f"expected one {RGB_PATTERN} folder, found {len(rgb)}")
    prefix = rgb[0].name[: -len("rgb")]
    roots = Roots(rgb[0], root / f"{prefix}depth", root / f"{prefix}textgt")
    for folder in (roots.depth, roots.textgt):
        if not folder.is_dir():
            raise InputError(folder, "Virtual KITTI 2 folder is missing")
    return roots


def frame_number(path: Path) -> int:
    """rgb_00042.jpg -> 42."""
    match = _FRAME_FILE.match(path.name)
    if match is None:
        raise InputError(path, "not a Virtual KITTI 2 image name (rgb_NNNNN.jpg)")
    return int(match.group(1))


def discover_vkitti2(root: str | Path, splits: tuple[str, ...] | None = None) -> list[FrameRef]:
    """Every Camera_0 frame under DATA, sorted by frame id; splits: keep these variations."""
    root = Path(root)
    roots = find_roots(root)
    refs = []
    for left in sorted(roots.rgb.glob("*/*/frames/rgb/Camera_0/rgb_*.jpg")):
        variation_dir = left.parents[3]
        scene, variation = variation_dir.parent.name, variation_dir.name
        if splits and variation not in splits:
            continue
        number = frame_number(left)
        stem = f"{number:0{FRAME_DIGITS}d}"
        place = f"{scene}/{variation}"
        frames = f"{place}/frames"
        files = (
            ("left", left),
            ("right", roots.rgb / frames / "rgb" / CAMERA_FOLDER.format(1) / f"rgb_{stem}.jpg"),
            ("depth", roots.depth / frames / "depth" / CAMERA_FOLDER.format(0)
             / f"depth_{stem}.png"),
            *((table, roots.textgt / place / f"{table}.txt") for table in TABLES),
        )  # fmt: skip
        refs.append(
            FrameRef(
                root=root,
                subset=place,
                frame_id=f"{scene}_{variation}_{stem}",
                split=variation,
                dataset=VKITTI2,
                files=tuple((role, path.relative_to(root).as_posix()) for role, path in files),
                location=f"{place}/{stem}",
            )
        )
    if not refs:
        raise InputError(roots.rgb, "no frames: expected <Scene>/<variation>/frames/rgb/Camera_0/")
    return sorted(refs, key=lambda r: r.frame_id)


# ------------------------------------------------------------------ text ground truth
@dataclass(frozen=True, eq=False)
class Table:
    """One text ground-truth file: its header and (n, count) values in file order, float64 with
    NaN in the text columns, whose strings are in `text`."""

    path: Path
    header: tuple[str, ...]
    numeric: np.ndarray  # (n, count) float64
    text: dict[str, np.ndarray]  # text column name -> (n,) str

    @property
    def columns(self) -> dict[str, np.ndarray]:
        """Column name -> (n,) values (for tables whose names are unique)."""
        return {
            name: self.text[name] if name in self.text else self.numeric[:, index]
            for index, name in enumerate(self.header)
        }

    def rows(self, frame: int, camera: int) -> np.ndarray:
        """(k,) int64 row indices of this frame and camera (columns frame, cameraID)."""
        return np.flatnonzero((self.numeric[:, 0] == frame) & (self.numeric[:, 1] == camera))


def _parse_table(
    path: Path, names: list[str] | None, count: int, text_columns: tuple[str, ...]
) -> Table:
    lines = [line.split() for line in read_input_text(path, "Virtual KITTI 2 table").splitlines()]
    lines = [tokens for tokens in lines if tokens]
    if not lines:
        raise InputError(path, "table is empty (no header row)")
    header = lines[0]
    if (names is not None and header != names) or len(header) != count:
        expected = " ".join(names) if names else f"{count} columns"
        raise InputError(path, f"header is {' '.join(header)!r}, expected {expected!r}", 1)
    for number, tokens in enumerate(lines[1:], start=2):
        if len(tokens) != count:
            raise InputError(path, f"row has {len(tokens)} values, expected {count}", number)
    body = np.array(lines[1:], dtype=object).reshape(-1, count)
    text = {name: body[:, i].astype(str) for i, name in enumerate(header) if name in text_columns}
    numeric = np.full(body.shape, np.nan)
    for index, name in enumerate(header):
        if name in text_columns:
            continue
        try:
            numeric[:, index] = body[:, index].astype(np.float64)
        except ValueError:
            raise InputError(path, f"column {name} holds a value that is not a number") from None
        if not np.all(np.isfinite(numeric[:, index])):
            raise InputError(path, f"column {name} holds a non-finite value")
    return Table(path, tuple(header), numeric, text)


@functools.lru_cache(maxsize=64)
def _cached_table(path: str, stamp: tuple[int, int], kind: str) -> Table:
    layouts = {
        "intrinsic": (None, INTRINSIC_COLUMNS, ()),
        "extrinsic": (None, EXTRINSIC_COLUMNS, ()),
        "pose": (POSE_HEADER.split(), len(POSE_HEADER.split()), ()),
        "bbox": (BBOX_HEADER.split(), len(BBOX_HEADER.split()), ("isMoving",)),
        "info": (INFO_HEADER.split(), len(INFO_HEADER.split()), ("label", "model", "color")),
    }
    names, count, text = layouts[kind]
    table = _parse_table(Path(path), names, count, text)
    if table.header[:2] != ("frame", "cameraID") and kind != "info":
        raise InputError(path, "header must start with 'frame cameraID'", 1)
    return table


def read_table(path: Path, kind: str) -> Table:
    """A text ground-truth file of this kind (TABLES), parsed once per process while unchanged."""
    try:
        stat = path.stat()
    except FileNotFoundError:
        raise InputError(path, f"{kind}.txt is missing") from None
    return _cached_table(str(path), (stat.st_mtime_ns, stat.st_size), kind)


def _one_row(table: Table, frame: int, camera: int) -> int:
    rows = table.rows(frame, camera)
    if len(rows) != 1:
        raise InputError(table.path, f"{len(rows)} rows for frame {frame} camera {camera}, not 1")
    return int(rows[0])


def _values(table: Table, row: int, first: int) -> np.ndarray:
    """(count - first,) float64: the values of a row from column index `first` on."""
    return table.numeric[row, first:]


def vkitti2_calibration(intrinsic: Table, extrinsic: Table, frame: int) -> Calibration:
    """The frame's rectified pair from both cameras' intrinsics and world -> camera extrinsics."""
    K = [intrinsic_matrix(*_values(intrinsic, _one_row(intrinsic, frame, c), 2)) for c in (0, 1)]
    if not np.array_equal(K[0], K[1]):
        raise InputError(intrinsic.path, f"frame {frame}: the two cameras' intrinsics differ")
    E = []
    for camera in (LEFT_CAMERA, RIGHT_CAMERA):
        matrix = _values(extrinsic, _one_row(extrinsic, frame, camera), 2).reshape(4, 4)
        if not np.allclose(matrix[3], [0, 0, 0, 1]):
            raise InputError(extrinsic.path, f"frame {frame} camera {camera}: last row not 0 0 0 1")
        E.append(matrix)
    relative = E[1] @ np.linalg.inv(E[0])  # Camera_0 -> Camera_1
    cos_angle = np.clip((np.trace(relative[:3, :3]) - 1) / 2, -1, 1)
    if np.arccos(cos_angle) > PAIR_ROTATION_TOLERANCE_RAD:
        raise InputError(
            extrinsic.path,
            f"frame {frame}: Camera_1 is rotated {np.degrees(np.arccos(cos_angle)):.4f} deg from "
            "Camera_0, not a rectified pair",
        )
    P2 = np.concatenate([K[0], np.zeros((3, 1))], axis=1)
    P3 = np.concatenate([K[1], K[1] @ relative[:3, 3:4]], axis=1)
    calib = Calibration.from_projections(P2, P3)
    problem = calib.rectified_pair_problem()
    if problem is not None:
        raise InputError(extrinsic.path, f"frame {frame}: {problem}")
    return calib


def occlusion_level(visible_share: np.ndarray) -> np.ndarray:
    """occupancy_ratio (n,) in [0, 1] -> (n,) int8 KITTI occlusion 0, 1 or 2."""
    return np.where(
        visible_share >= FULLY_VISIBLE_SHARE,
        0,
        np.where(visible_share >= PARTLY_VISIBLE_SHARE, 1, 2),
    ).astype(np.int8)


def vkitti2_objects(pose: Table, bbox: Table, info: Table, frame: int) -> ObjectLabels:
    """Camera_0's objects of the frame, sorted by trackID, as KITTI labels (module docstring)."""
    pose_rows = pose.rows(frame, LEFT_CAMERA)
    box_rows = bbox.rows(frame, LEFT_CAMERA)
    box_by_track = {int(bbox.columns["trackID"][r]): r for r in box_rows}
    label_by_track = dict(
        zip(info.columns["trackID"].astype(int), info.columns["label"], strict=True)
    )
    tracks = sorted(int(pose.columns["trackID"][r]) for r in pose_rows)
    pose_by_track = {int(pose.columns["trackID"][r]): r for r in pose_rows}
    kept = [t for t in tracks if t in box_by_track]
    for track in kept:
        if label_by_track.get(track) not in KITTI_TYPES:
            label = label_by_track.get(track)
            raise InputError(info.path, f"track {track}: label {label!r} is not a KITTI type")
    if not kept:
        return ObjectLabels.empty()
    p = np.array([pose_by_track[t] for t in kept])
    b = np.array([box_by_track[t] for t in kept])
    P, B = pose.columns, bbox.columns
    return ObjectLabels(
        type=tuple(str(label_by_track[t]) for t in kept),
        truncated=np.clip(B["truncation_ratio"][b], 0.0, 1.0),
        occluded=occlusion_level(B["occupancy_ratio"][b]),
        alpha=wrap_angle(P["alpha"][p]),
        bbox=np.stack([B["left"][b], B["top"][b], B["right"][b], B["bottom"][b]], axis=1),
        dimensions=np.stack([P["height"][p], P["width"][p], P["length"][p]], axis=1),
        location=np.stack([P[f"camera_space_{axis}"][p] for axis in "XYZ"], axis=1),
        rotation_y=wrap_angle(P["rotation_camera_space_y"][p]),
    )


def depth_to_disparity(
    depth: np.ndarray, fu: float, baseline: float
) -> tuple[np.ndarray, np.ndarray]:
    """depth (H, W) uint16 cm -> disparity (H, W) float64 px = fu * baseline / depth m (inf where
    the depth is 0) and the (H, W) bool sky mask (SKY_DEPTH_VALUE: no ground truth)."""
    metres = depth.astype(np.float64) / DEPTH_UNITS_PER_M
    with np.errstate(divide="ignore"):
        disparity = fu * baseline / metres
    return disparity, depth == SKY_DEPTH_VALUE


def read_vkitti2_frame(
    ref: FrameRef, allow_missing_right: bool = False, decode_images: bool = False
) -> Frame:
    """Read and validate one Virtual KITTI 2 frame; InputError names the file at fault."""
    pair = read_stereo_pair(ref.file("left"), ref.file("right"), allow_missing_right, decode_images)
    width, height = pair[2:]
    frame = frame_number(ref.file("left"))
    tables = {kind: read_table(ref.file(kind), kind) for kind in TABLES}
    calib = vkitti2_calibration(tables["intrinsic"], tables["extrinsic"], frame)
    depth_path = ref.file("depth")
    depth = decode_png(read_input_bytes(depth_path, "depth image"), depth_path)
    if depth.dtype != np.uint16 or depth.shape != (height, width):
        raise InputError(
            depth_path,
            f"depth must be 16-bit grey {width}x{height} like the image, got {depth.dtype} "
            f"{depth.shape}",
        )
    disparity, sky = depth_to_disparity(depth, calib.fu, calib.baseline)
    dense = encode_dense_disparity(disparity, no_ground_truth=sky)
    return frame_from_pair(
        ref,
        pair,
        calib=calib,
        velodyne=no_scan(),
        labels=vkitti2_objects(tables["pose"], tables["bbox"], tables["info"], frame),
        has_labels=True,
        dataset=VKITTI2,
        has_lidar=False,
        missing_calibration=PAIR_ONLY_MISSING,
        disparity_dense_png=dense.png,
        num_dense_pixels=dense.valid_pixels,
        num_dense_dropped=dense.dropped_pixels,
    )
