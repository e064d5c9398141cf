"""The Scene Flow datasets (FlyingThings3D, Driving, Monkaa) as their archives unpack, one subset
a folder:

    DATA/FlyingThings3D/frames_cleanpass|frames_finalpass/TRAIN|TEST/A|B|C/NNNN/left|right/NNNN.png
    DATA/FlyingThings3D/disparity/TRAIN|TEST/A|B|C/NNNN/left/NNNN.pfm
    DATA/Driving/frames_*pass/15mm_focallength|35mm_focallength/scene_forwards|scene_backwards/
        fast|slow/left|right/NNNN.png                      (and disparity/... alike)
    DATA/Monkaa/frames_*pass/<scene>/left|right/NNNN.png   (and disparity/<scene>/left/NNNN.pfm)

Subset folders are matched without regard to case. Every pass found is read (a frame of each pass
is its own row: same disparity, other images). The left view's disparity (PFM, px, positive) is
the dense ground truth; there is no LiDAR and there are no objects.

Cameras, as the dataset's authors document them (Scene Flow datasets page, "Camera data"): a
32 x 18 mm sensor imaged at 960 x 540 px, focal length 35 mm = 1050 px in FlyingThings3D, Monkaa
and Driving's 35mm_focallength scenes, 15 mm = 450 px in Driving's 15mm_focallength scenes,
principal point (479.5, 269.5) px. The baseline is 1 scene unit (Blender units, not metres):
disparities are in pixels, so disparity training never needs it, and the `baseline` column holds
1.0, a nominal value; depths derived from it are in scene units.

Splits: FlyingThings3D's TRAIN -> "train", TEST -> "test"; Driving and Monkaa -> "train".
Frame ids are "<subset>_<pass>_<path parts>", e.g. flyingthings3d_clean_TRAIN_A_0000_0006,
unique across subsets and passes and file-safe.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pipeline.geometry.calibration import Calibration
from pipeline.io.camera import PAIR_ONLY_MISSING, ideal_pair, intrinsic_matrix
from pipeline.io.dense import encode_dense_disparity
from pipeline.io.errors import InputError
from pipeline.io.frame import Frame, frame_from_pair
from pipeline.io.images import read_stereo_pair
from pipeline.io.labels import ObjectLabels
from pipeline.io.pfm import read_pfm
from pipeline.io.refs import SCENEFLOW, FrameRef
from pipeline.io.velodyne import no_scan

#: Subset folder (lower case) -> the name used in frame ids.
SUBSETS = {"flyingthings3d": "flyingthings3d", "driving": "driving", "monkaa": "monkaa"}
#: Render pass folders -> the short name used in frame ids.
PASSES = {"frames_cleanpass": "clean", "frames_finalpass": "final"}
DISPARITY_FOLDER = "disparity"
LEFT_FOLDER, RIGHT_FOLDER = "left", "right"
IMAGE_SUFFIX, DISPARITY_SUFFIX = ".png", ".pfm"

#: The documented camera (see the module docstring).
IMAGE_SIZE = (960, 540)  # (W, H) px
FOCAL_35MM_PX = 1050.0
FOCAL_15MM_PX = 450.0
FOCAL_15MM_FOLDER = "15mm_focallength"
PRINCIPAL_POINT_PX = (479.5, 269.5)
BASELINE_SCENE_UNITS = 1.0

#: FlyingThings3D's top folders -> split names; other subsets are all "train".
FLYINGTHINGS_SPLITS = {"TRAIN": "train", "TEST": "test"}
DEFAULT_SPLIT = "train"
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


def focal_length_px(relative: Path) -> float:
    """The documented focal length of the frame at `relative` (its path under a pass folder)."""
    return FOCAL_15MM_PX if FOCAL_15MM_FOLDER in relative.parts else FOCAL_35MM_PX


def sceneflow_calibration(focal_px: float) -> Calibration:
    """The Scene Flow camera pair of this focal length -> Calibration (rect = left camera)."""
    cu, cv = PRINCIPAL_POINT_PX
    P2, P3 = ideal_pair(intrinsic_matrix(focal_px, focal_px, cu, cv), BASELINE_SCENE_UNITS)
    return Calibration.from_projections(P2, P3)


def _split_of(subset: str, relative: Path) -> str:
    if subset == "flyingthings3d":
        top = relative.parts[0]
        if top not in FLYINGTHINGS_SPLITS:
            raise InputError(relative, f"FlyingThings3D frames lie in TRAIN/ or TEST/, not {top}/")
        return FLYINGTHINGS_SPLITS[top]
    return DEFAULT_SPLIT


def frame_id_for(subset: str, pass_name: str, relative: Path) -> str:
    """subset key, pass folder, left image path under the pass folder -> the file-safe frame id."""
    parts = [p for p in relative.with_suffix("").parts if p != LEFT_FOLDER]
    return "_".join(_UNSAFE.sub("-", p) for p in (subset, PASSES[pass_name], *parts))


def discover_sceneflow(root: str | Path, splits: tuple[str, ...] | None = None) -> list[FrameRef]:
    """Every Scene Flow frame under root (see the module docstring), sorted by frame id.

    splits: keep only frames of these splits ("train", "test"). InputError for a missing root,
    no subset folder, or no frame at all.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "dataset folder does not exist")
    subset_dirs = sorted(p for p in root.iterdir() if p.is_dir() and p.name.lower() in SUBSETS)
    if not subset_dirs:
        raise InputError(root, "no Scene Flow subset folder (FlyingThings3D, Driving, Monkaa)")
    refs: dict[str, FrameRef] = {}
    for subset_dir in subset_dirs:
        subset = SUBSETS[subset_dir.name.lower()]
        for pass_name in PASSES:
            pass_dir = subset_dir / pass_name
            if not pass_dir.is_dir():
                continue
            for left in sorted(pass_dir.rglob(f"{LEFT_FOLDER}/*{IMAGE_SUFFIX}")):
                ref = _frame_ref(root, subset_dir, subset, pass_name, left)
                if splits and ref.split not in splits:
                    continue
                if ref.frame_id in refs:
                    raise InputError(left, f"frame id {ref.frame_id} is not unique")
                refs[ref.frame_id] = ref
    if not refs:
        raise InputError(root, "no Scene Flow frames: expected <subset>/frames_*pass/**/left/*.png")
    return [refs[key] for key in sorted(refs)]


def _frame_ref(root: Path, subset_dir: Path, subset: str, pass_name: str, left: Path) -> FrameRef:
    relative = left.relative_to(subset_dir / pass_name)  # TRAIN/A/0000/left/0006.png
    parts = list(relative.parts)
    parts[-2] = RIGHT_FOLDER
    right = subset_dir / pass_name / Path(*parts)
    parts[-2] = LEFT_FOLDER
    disparity = subset_dir / DISPARITY_FOLDER / Path(*parts).with_suffix(DISPARITY_SUFFIX)
    files = tuple(
        (role, path.relative_to(root).as_posix())
        for role, path in (("left", left), ("right", right), ("disparity", disparity))
    )
    scene = relative.parent.parent.as_posix()  # TRAIN/A/0000
    return FrameRef(
        root=root,
        subset=f"{subset_dir.name}/{pass_name}",
        frame_id=frame_id_for(subset, pass_name, relative),
        split=_split_of(subset, relative),
        dataset=SCENEFLOW,
        files=files,
        location=f"{subset_dir.name}/{pass_name}/{scene}/{left.stem}",
    )


def read_sceneflow_frame(
    ref: FrameRef, allow_missing_right: bool = False, decode_images: bool = False
) -> Frame:
    """Read and validate one Scene Flow frame; InputError names the file at fault."""
    left_path, disparity_path = ref.file("left"), ref.file("disparity")
    pair = read_stereo_pair(left_path, ref.file("right"), allow_missing_right, decode_images)
    width, height = pair[2:]
    if (width, height) != IMAGE_SIZE:
        raise InputError(
            left_path,
            f"image is {width}x{height}; the documented Scene Flow camera is "
            f"{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}",
        )
    disparity = read_pfm(disparity_path)
    if disparity.shape != (height, width):
        raise InputError(
            disparity_path,
            f"disparity has shape {disparity.shape} (H, W[, C]); expected one channel of "
            f"{height} x {width} like the left image",
        )
    dense = encode_dense_disparity(disparity)
    relative = left_path.relative_to(ref.root / ref.subset)  # under the pass folder
    return frame_from_pair(
        ref,
        pair,
        calib=sceneflow_calibration(focal_length_px(relative)),
        velodyne=no_scan(),
        labels=ObjectLabels.empty(),
        has_labels=False,
        dataset=SCENEFLOW,
        has_lidar=False,
        missing_calibration=PAIR_ONLY_MISSING,
        disparity_dense_png=dense.png,
        num_dense_pixels=dense.valid_pixels,
        num_dense_dropped=dense.dropped_pixels,
    )


def left_disparity_px(ref: FrameRef) -> np.ndarray:
    """The frame's left disparity as the PFM holds it, (H, W) float32 px (for checks and tests)."""
    return read_pfm(ref.file("disparity"))
