"""The frame table: one Parquet row a stereo frame, with every column's meaning, units and frame.

Four dataset layouts fill it (the `dataset` column): KITTI object, KITTI raw, Scene Flow and
Virtual KITTI 2. What a layout does not have is null (calibration of sensors it lacks, dense
ground truth); LiDAR-derived columns of layouts without LiDAR hold what the stages compute from
an empty scan (no measurement anywhere). DATASET_CONTENTS says per dataset what each column holds.

Coordinate frames are those of `pipeline.geometry.calibration`: rect (rectified camera 0, x right,
y down, z forward, m), image 2 pixels (u right, v down, pixel centres at integers), and (u, v, d) with
d = u_left - u_right in px on the full-resolution left image.
The descriptions are carried in each Arrow field's metadata under b"description" and rendered
into schemas/frames.md by `python -m schemas`.
"""

from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

SCHEMA_NAME = "frames"
SCHEMA_VERSION = 3
#: Key of the schema-level JSON metadata (versions, configuration and its hash).
METADATA_KEY = b"stereo_pipeline"
DESCRIPTION_KEY = b"description"


@dataclass(frozen=True)
class Column:
    """One column (or struct field): name, Arrow type, and its meaning with units and frame."""

    name: str
    type: pa.DataType
    description: str
    nullable: bool = False

    def field(self) -> pa.Field:
        return pa.field(
            self.name, self.type, self.nullable, metadata={DESCRIPTION_KEY: self.description}
        )


def _vector(size: int) -> pa.DataType:
    return pa.list_(pa.float64(), size)


OBJECT_FIELDS: tuple[Column, ...] = (
    Column("type", pa.string(), "KITTI class as written: Car, Van, ..., DontCare."),
    Column("truncated", pa.float64(), "Fraction of the object outside the image, 0..1 (-1 for DontCare)."),
    Column("occluded", pa.int8(), "Occlusion level: 0 visible, 1 partly, 2 largely, 3 unknown (-1 DontCare)."),
    Column("alpha", pa.float64(), "Observation angle rotation_y - atan2(x, z), rad, [-pi, pi)."),
    Column("bbox", _vector(4), "2D box in image 2 (x1, y1, x2, y2), px."),
    Column("dimensions", _vector(3), "3D box size (h, w, l), m."),
    Column("location", _vector(3), "Bottom-face centre (x, y, z) in rect coordinates, m."),
    Column("rotation_y", pa.float64(), "Heading about the rect y axis, rad, [-pi, pi)."),
    Column("difficulty", pa.int8(), "Devkit level: 0 easy, 1 moderate, 2 hard, -1 none."),
    Column("num_lidar_points", pa.int32(), "Velodyne points inside the 3D box (whole scan); -1 for DontCare."),
    Column("uvd_min", _vector(3), "Cost-volume box minimum (u px, v px, d px) over the 8 projected corners, unpadded; NaN when a corner is < min_corner_depth_m in front (and DontCare)."),
    Column("uvd_max", _vector(3), "Cost-volume box maximum (u px, v px, d px) over the 8 projected corners, unpadded; NaN as uvd_min."),
    Column("uvd_center", _vector(3), "Projection (u px, v px, d px) of the 3D centre (x, y - h/2, z); NaN as uvd_min."),
    Column("in_volume", pa.bool_(), "Object lies in the cost volume: finite box, d range in (0, max_disparity], centre in the image, not DontCare."),
    Column("best_anchor_iou", pa.float64(), "3D IoU of the object's best anchor (padded boxes); NaN unless matched (in volume, difficulty 0..2, a template of its class)."),
    Column("occupancy", pa.binary(), "Occupancy RoI: np.packbits of the C-order (d, v, u) R x R x R bool grid over uvd_min..uvd_max, a cell set where a LiDAR pixel lies; null when not in volume.", nullable=True),
    Column("occupancy_points", pa.int32(), "LiDAR disparity pixels inside uvd_min..uvd_max (0 when not in volume)."),
    Column("disparity_roi", pa.list_(pa.float32()), "R x R (v, u) C-order grid over the box's u/v extent: mean LiDAR disparity px per cell, 0 where none; null when not in volume.", nullable=True),
)  # fmt: skip

FRAME_COLUMNS: tuple[Column, ...] = (
    Column("frame_id", pa.string(), "Frame id, unique and file-safe: '000123' (KITTI object), '<drive>_<10 digits>' (raw), '<subset>_<pass>_<path>' (Scene Flow), '<Scene>_<variation>_<NNNNN>' (Virtual KITTI 2)."),
    Column("split", pa.string(), "Split the frame came from: list name (train, val, test), subset folder, Scene Flow train/test, or Virtual KITTI 2 variation."),
    Column("source", pa.string(), "Location relative to the dataset root: 'training/000123', '<date>/<drive>/<frame>', ..."),
    Column("dataset", pa.string(), "Layout the row was read from: kitti-object, kitti-raw, sceneflow or vkitti2."),
    Column("left_png", pa.binary(), "Left colour image, the original file's bytes: PNG (KITTI image_2 / image_02, Scene Flow left), JPEG (Virtual KITTI 2 Camera_0)."),
    Column("right_png", pa.binary(), "Right colour image, the original file's bytes (PNG or JPEG as left_png); null when allowed missing.", nullable=True),
    Column("width", pa.int32(), "Image width W, px, from the image header."),
    Column("height", pa.int32(), "Image height H, px, from the image header."),
    Column("P2", _vector(12), "Projection rect -> left image, (3, 4) row-major."),
    Column("P3", _vector(12), "Projection rect -> right image, (3, 4) row-major."),
    Column("P0", _vector(12), "Projection rect -> image 0 (left grey), (3, 4) row-major; null without grey cameras.", nullable=True),
    Column("P1", _vector(12), "Projection rect -> image 1 (right grey), (3, 4) row-major; null without grey cameras.", nullable=True),
    Column("R0_rect", _vector(9), "Rectifying rotation camera 0 -> rect, (3, 3) row-major (identity where rect is the left camera)."),
    Column("Tr_velo_to_cam", _vector(12), "Velodyne -> camera 0 rigid transform, (3, 4) row-major, m; null without LiDAR.", nullable=True),
    Column("Tr_imu_to_velo", _vector(12), "IMU -> velodyne rigid transform, (3, 4) row-major, m; null without IMU.", nullable=True),
    Column("fu", pa.float64(), "Horizontal focal length of the left image, px (P2[0,0])."),
    Column("fv", pa.float64(), "Vertical focal length of the left image, px (P2[1,1])."),
    Column("cu", pa.float64(), "Principal point column of the left image, px (P2[0,2])."),
    Column("cv", pa.float64(), "Principal point row of the left image, px (P2[1,2])."),
    Column("baseline", pa.float64(), "Stereo baseline (P2[0,3] - P3[0,3]) / P2[0,0], m (Scene Flow: 1 scene unit, nominal)."),
    Column("disparity_png", pa.binary(), "Sparse LiDAR disparity of the left image: uint16 PNG, value round(256 d px), 0 = none (all 0 without LiDAR)."),
    Column("num_lidar_in_image", pa.int32(), "LiDAR points in front of the camera whose rounded pixel is in the left image (0 without LiDAR)."),
    Column("num_lidar_pixels", pa.int32(), "Pixels of disparity_png holding a measurement (0 without LiDAR)."),
    Column("disparity_dense_png", pa.binary(), "Dense ground-truth disparity of the left image: uint16 PNG, value round(256 d px), 0 = invalid; null without dense ground truth.", nullable=True),
    Column("num_dense_pixels", pa.int32(), "Pixels of disparity_dense_png holding a value; null with it.", nullable=True),
    Column("num_dense_dropped", pa.int32(), "Source disparities disparity_dense_png cannot hold (not finite, < 1/512 px, >= 255.998 px), stored as 0; null with it.", nullable=True),
    Column("objects", pa.list_(pa.struct([c.field() for c in OBJECT_FIELDS])), "Labelled objects in file order (KITTI label_2, DontCare rows kept; Virtual KITTI 2 cars); empty without labels."),
    Column("anchor_grid", pa.list_(pa.int32(), 4), "Anchor grid shape (T templates, D levels, Hs, Ws), Hs = ceil(H/s), Ws = ceil(W/s)."),
    Column("anchor_pos_index", pa.list_(pa.int64()), "Positive anchors, sorted flat index ((t*D + k)*Hs + j)*Ws + i; voxel (k, j, i) is u = s*i + (s-1)/2, v = s*j + (s-1)/2, d = s_d*k px; never k = 0."),
    Column("anchor_pos_object", pa.list_(pa.int32()), "For each positive anchor, its object: an index into objects."),
    Column("anchor_pos_box", pa.list_(pa.list_(pa.float32(), 6)), "For each positive anchor, its padded (u, v, d) box (u_min, v_min, d_min, u_max, v_max, d_max) px."),
    Column("anchor_pos_delta", pa.list_(pa.list_(pa.float32(), 6)), "For each positive anchor, regression targets (du, dv, dd, lu, lv, ld) of pipeline.geometry.uvd.encode: centre offsets over anchor extents, log extent ratios."),
    Column("anchor_ignore_index", pa.list_(pa.int64()), "Ignored anchors (between thresholds, DontCare, neutral classes, unmatched objects), sorted flat index; every other anchor is negative."),
)  # fmt: skip

#: The datasets, in the order DATASET_CONTENTS lists them (pipeline.io.refs.DATASETS).
DATASET_NAMES = ("kitti-object", "kitti-raw", "sceneflow", "vkitti2")
#: What each dataset puts in the columns whose content depends on it: column -> one entry per
#: dataset of DATASET_NAMES. Columns not listed hold the same kind of value for every dataset.
DATASET_CONTENTS: dict[str, tuple[str, str, str, str]] = {
    "split": ("ImageSets list name, or training / testing", "split list name (train_files.txt -> train), or raw", "train (FlyingThings3D TRAIN, Driving, Monkaa) / test (FlyingThings3D TEST)", "variation (clone, 15-deg-left, ...)"),
    "left_png": ("image_2 PNG", "image_02 PNG (or .jpg on disk)", "frames_*pass left PNG", "Camera_0 JPEG"),
    "right_png": ("image_3 PNG", "image_03 PNG", "right PNG", "Camera_1 JPEG"),
    "P2": ("calib P2", "P_rect_02", "K [I | 0], f = 1050 px (450 px Driving 15 mm), c = (479.5, 269.5)", "K_0 [I | 0] (rect = Camera_0)"),
    "P3": ("calib P3", "P_rect_03", "K [I | (-1, 0, 0)]", "K_1 [I | t], t of E_1 inv(E_0)"),
    "P0": ("calib P0", "P_rect_00", "null", "null"),
    "P1": ("calib P1", "P_rect_01", "null", "null"),
    "R0_rect": ("calib R0_rect", "R_rect_00", "identity", "identity"),
    "Tr_velo_to_cam": ("calib Tr_velo_to_cam", "[R | T] of calib_velo_to_cam", "null", "null"),
    "Tr_imu_to_velo": ("calib Tr_imu_to_velo", "[R | T] of calib_imu_to_velo", "null", "null"),
    "baseline": ("from P2, P3 (0.5327 m on 2011_09_26)", "from P2, P3", "1.0 (one scene unit, nominal)", "from the extrinsics (0.532725 m)"),
    "disparity_png": ("from the velodyne scan", "from velodyne_points", "all 0 (no LiDAR)", "all 0 (no LiDAR)"),
    "num_lidar_in_image": ("count", "count", "0", "0"),
    "num_lidar_pixels": ("count", "count", "0", "0"),
    "disparity_dense_png": ("disp_occ_0 PNG as it is where present (synthetic, stereo 2015), else null", "null", "left PFM, quantized", "f b / depth (depth PNG, cm); sky / beyond 655.35 m = 0"),
    "num_dense_pixels": ("count, or null", "null", "count", "count"),
    "num_dense_dropped": ("0, or null", "null", "PFM values not finite, >= 255.998 px or < 1/512 px", "depths nearer than f b / 255.998"),
    "objects": ("label_2 rows, DontCare kept", "empty", "empty", "Camera_0 pose.txt + bbox.txt + info.txt rows"),
    "objects.num_lidar_points": ("count", "(no objects)", "(no objects)", "0 (no LiDAR)"),
    "objects.occupancy": ("from LiDAR pixels", "(no objects)", "(no objects)", "all cells empty (no LiDAR)"),
}  # fmt: skip

#: Columns stored as they are, without statistics: PNG and JPEG bytes gain nothing from a second
#: compression, and their min / max answer no query. Every other column is zstd-compressed, but:
UNCOMPRESSED_COLUMNS = ("left_png", "right_png", "disparity_png", "disparity_dense_png")
#: float32 regression targets, stored plain: zstd takes about 15 % off them for 0.5 ms a
#: synthetic frame (32 frames written side by side both ways, one core).
PLAIN_COLUMNS = ("anchor_pos_box", "anchor_pos_delta")
#: Sorted int64 index lists, delta-encoded (Parquet's DELTA_BINARY_PACKED) before zstd: most
#: neighbouring anchors differ by one, so a value takes a bit or two. The anchors' ignore list
#: of a synthetic frame shrinks 10x, and writing it costs less than storing it plain.
DELTA_COLUMNS = ("anchor_pos_index", "anchor_ignore_index")


def frame_schema(metadata: dict[bytes, bytes] | None = None) -> pa.Schema:
    """The Arrow schema of a frame shard, with the given schema-level metadata."""
    return pa.schema([c.field() for c in FRAME_COLUMNS], metadata=metadata)
