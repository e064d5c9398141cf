"""KITTI calibration of one frame: projection and the (u, v, d) camera (files: pipeline.io.calib).

Coordinate frames (right-handed, metres unless stated):
- velodyne: x forward, y left, z up, origin at the LiDAR.
- rect: rectified camera 0, x right, y down, z forward. KITTI labels live here, not in camera 2.
- image 2 / image 3: pixels of the left / right colour camera, u right, v down, pixel centres
  at integer coordinates (0-based).
- (u, v, d): u and v in image 2, disparity d = u_left - u_right in pixels, from P2 and P3.

A rect point X projects as x = P2 @ [X, 1]; a LiDAR point as
P2 @ R0_rect(4x4) @ Tr_velo_to_cam(4x4) @ [X, 1].
The baseline is (P2[0,3] - P3[0,3]) / P2[0,0] (0.5327 m on the 2011_09_26 calibration), never a
hard-coded 0.54 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Every key of a KITTI object calibration file, with the shape of its matrix.
CALIBRATION_SHAPES: dict[str, tuple[int, int]] = {
    "P0": (3, 4),
    "P1": (3, 4),
    "P2": (3, 4),
    "P3": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
    "Tr_imu_to_velo": (3, 4),
}


def _homogeneous(matrix: np.ndarray) -> np.ndarray:
    """(3, 3) or (3, 4) -> (4, 4) float64, padded with the identity's last row and column."""
    out = np.eye(4)
    out[: matrix.shape[0], : matrix.shape[1]] = matrix
    return out


@dataclass(frozen=True, eq=False)
class Calibration:
    """The calibration of one KITTI frame; matrices are float64 with the shapes above."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray

    @classmethod
    def from_projections(cls, P2: np.ndarray, P3: np.ndarray) -> Calibration:
        """P2, P3 (3, 4) of a rectified colour pair, rect = the left camera's frame -> the
        Calibration of that pair alone: P0 = P2 and P1 = P3, identity R0_rect and transforms as
        placeholders (a layout without grey cameras, LiDAR or IMU; a crop's anchors, which read
        P2 and P3 only)."""
        P2 = np.array(P2, dtype=np.float64)
        P3 = np.array(P3, dtype=np.float64)
        return cls(P0=P2.copy(), P1=P3.copy(), P2=P2, P3=P3, R0_rect=np.eye(3),
                   Tr_velo_to_cam=np.eye(3, 4), Tr_imu_to_velo=np.eye(3, 4))  # fmt: skip

    def rectified_pair_problem(self) -> str | None:
        """Why P2 and P3 are not a rectified pair (the same intrinsics, only translations differ,
        a positive baseline), or None when they are."""
        if self.P2[0, 0] <= 0 or self.P2[1, 1] <= 0:
            return "P2 has a non-positive focal length"
        if not np.allclose(self.P2[:, :3], self.P3[:, :3], rtol=1e-6, atol=1e-9):
            return "P2 and P3 have different intrinsics: not a rectified pair"
        if self.baseline <= 0:
            return f"baseline {self.baseline:.4f} m is not positive"
        return None

    # ----------------------------------------------------------------- derived intrinsics
    @property
    def fu(self) -> float:
        """Horizontal focal length of image 2, px."""
        return float(self.P2[0, 0])

    @property
    def fv(self) -> float:
        """Vertical focal length of image 2, px."""
        return float(self.P2[1, 1])

    @property
    def cu(self) -> float:
        """Principal point column of image 2, px."""
        return float(self.P2[0, 2])

    @property
    def cv(self) -> float:
        """Principal point row of image 2, px."""
        return float(self.P2[1, 2])

    @property
    def baseline(self) -> float:
        """Stereo baseline between cameras 2 and 3, m: (P2[0,3] - P3[0,3]) / P2[0,0]."""
        return float((self.P2[0, 3] - self.P3[0, 3]) / self.P2[0, 0])

    @property
    def velo_to_rect(self) -> np.ndarray:
        """(4, 4) float64 transform from velodyne to rect coordinates."""
        return _homogeneous(self.R0_rect) @ _homogeneous(self.Tr_velo_to_cam)

    # ----------------------------------------------------------------- transforms
    def velo_points_to_rect(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3+) velodyne m -> (N, 3) float64 rect m (extra columns ignored)."""
        return apply_affine(self.velo_to_rect[:3], points[:, :3])

    def velo_points_with_projections(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (N, 3+) velodyne m -> rect (N, 3) float64 m and image (N, 5) float64, the
        homogeneous stereo_rows @ [rect, 1] (uvd_of_stereo_rows turns them into (u, v, d)). One
        (8, 3) @ (3, N) product of the composed transforms reads the scan once (P @ R0 @ Tr, as
        the devkit writes the projection)."""
        transform = self.velo_to_rect
        rows = np.vstack([transform[:3], self.stereo_rows @ transform])
        product = apply_affine(rows, points[:, :3])
        return product[:, :3], product[:, 3:]

    def rect_points_to_velo(self, rect: np.ndarray) -> np.ndarray:
        """rect (N, 3) m -> (N, 3) float64 velodyne m (the inverse of velo_points_to_rect)."""
        return apply_affine(np.linalg.inv(self.velo_to_rect)[:3], rect)

    @property
    def stereo_rows(self) -> np.ndarray:
        """(5, 4) float64: the rows of P2 and rows 0 and 2 of P3, what a point's (u, v, d)
        needs (uvd_of_stereo_rows)."""
        return np.vstack([self.P2, self.P3[[0, 2]]])

    def project_rect_to_uvd(self, rect: np.ndarray) -> np.ndarray:
        """rect (..., 3) m -> (..., 3) float64 (u px, v px, d px) in image 2; points need z > 0."""
        rect = np.asarray(rect, dtype=np.float64)
        image = apply_affine(self.stereo_rows, rect.reshape(-1, 3))
        return uvd_of_stereo_rows(image).reshape(rect.shape)

    def uvd_to_rect(self, uvd: np.ndarray) -> np.ndarray:
        """uvd (..., 3) (u px, v px, d px > 0) in image 2 -> (..., 3) float64 rect m.

        The exact inverse of project_rect_to_uvd: each point solves the three linear equations
        u*P2[2] - P2[0], v*P2[2] - P2[1] and (u - d)*P3[2] - P3[0] applied to [X, 1] = 0, so the
        translation terms of P2 and P3 (camera 2's offset from camera 0) are honoured.
        """
        uvd = np.asarray(uvd, dtype=np.float64)
        flat = uvd.reshape(-1, 3)
        if not np.all(flat[:, 2] > 0):
            raise ValueError("uvd_to_rect needs disparities > 0 (d = 0 is infinitely far)")
        u, v, d = flat[:, 0:1], flat[:, 1:2], flat[:, 2:3]
        rows = np.stack(
            [
                u * self.P2[2] - self.P2[0],
                v * self.P2[2] - self.P2[1],
                (u - d) * self.P3[2] - self.P3[0],
            ],
            axis=1,
        )  # (N, 3, 4)
        rect = np.linalg.solve(rows[:, :, :3], -rows[:, :, 3:4])[:, :, 0]
        return rect.reshape(uvd.shape)

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """disparity (...) px > 0 -> (...) float64 depth, m, the usual f * baseline / d.

        This is the depth the literature's metrics use. It is not exact: KITTI's P2 and P3 also
        translate along z (P[2,3] of a few mm), which moves true depth by up to about 0.5 % near
        the image edges; uvd_to_rect is the exact inverse where that matters (labels, anchors).
        """
        return depth_from_disparity(disparity, self.fu, self.baseline, no_disparity=np.inf)


def depth_from_disparity(
    disparity: np.ndarray, fu: float, baseline: float, no_disparity: float = 0.0
) -> np.ndarray:
    """disparity (...) px; fu px; baseline m -> (...) float64 depth fu * baseline / d, m, and
    `no_disparity` where d <= 0 (0: "no measurement" in ground truth; inf: "infinitely far")."""
    d = np.asarray(disparity, dtype=np.float64)
    return np.divide(fu * baseline, d, out=np.full_like(d, no_disparity), where=d > 0)


def uvd_of_stereo_rows(image: np.ndarray) -> np.ndarray:
    """image (N, 5) homogeneous Calibration.stereo_rows @ [X, 1] -> (N, 3) float64 (u px, v px,
    d px) in image 2: u = a / w, v = b / w with (a, b, w) of P2, d = u - a' / w' with P3's."""
    return np.stack(uvd_of_stereo_columns(*(image[:, c] for c in range(5))), axis=1)


def uvd_of_stereo_columns(
    a: np.ndarray, b: np.ndarray, w: np.ndarray, a_right: np.ndarray, w_right: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The five (N,) columns of uvd_of_stereo_rows' image -> u, v, d (N,) float64 px, its values:
    for callers that hold the columns apart (a gather of each is faster than of (N, 5) rows)."""
    u_left = a / w
    return u_left, b / w, u_left - a_right / w_right


def project(P: np.ndarray, rect: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P (3, 4), rect (..., 3) m -> u (...), v (...) px and the homogeneous w (...)."""
    rect = np.asarray(rect, dtype=np.float64)
    image = apply_affine(P, rect.reshape(-1, 3)).reshape(rect.shape)
    w = image[..., 2]
    return image[..., 0] / w, image[..., 1] / w, w


def apply_affine(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """matrix (k, 4), points (N, 3) (any float dtype, any strides) -> (N, k) float64:
    points @ matrix[:, :3].T + matrix[:, 3].

    Computed as (k, 3) @ (3, N) into a (k, N) buffer, returned as its (N, k) transpose (column
    j of the result is contiguous): the same values as the row-major product, about a third of
    the time of BLAS's (N, 3) @ (3, k) for a KITTI scan. A float32 scan is read as it is (numpy
    casts inside the product), not copied to float64 first: 0.44 against 0.95 ms (copy 0.59,
    product 0.36) for a scan's velodyne -> rect, measured side by side.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    rows = np.empty((len(matrix), len(points)))
    np.matmul(matrix[:, :3], np.asarray(points).T, out=rows)
    rows += matrix[:, 3:4]
    return rows.T
