"""Boxes drawn the one way every picture of the project draws them: a 3D box's edges over an image
(projected with P2) and its footprint from above, in a bird's-eye axes of one range.

Image pictures are BGR uint8 arrays (OpenCV); bird's-eye axes are matplotlib's, rect x to the
right and rect z forward, in m.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from pipeline.geometry.boxes3d import BOX_EDGES, FOOTPRINT_CORNERS
from pipeline.geometry.calibration import Calibration

#: Bird's-eye range, m: x in [-range / 2, range / 2], z in [0, range]; KITTI labels reach ~80 m.
BEV_RANGE_M = 80.0
LABEL_FONT_SCALE = 0.4
#: The lowest a box's text sits, px from the top, so that it stays readable inside the image.
LABEL_MIN_Y_PX = 10


def draw_box_edges(
    image: np.ndarray, corners: np.ndarray, calib: Calibration, colour: tuple[int, int, int],
    text: str | None = None,
) -> bool:  # fmt: skip
    """Draw one box's (8, 3) rect m corners onto a BGR image in place, with text above it;
    False (nothing drawn) when a corner is not in front of the camera."""
    if corners[:, 2].min() <= 0:
        return False
    uv = np.round(calib.project_rect_to_uvd(corners)[:, :2]).astype(int)
    for a, b in BOX_EDGES:
        cv2.line(image, tuple(uv[a]), tuple(uv[b]), colour, 1, cv2.LINE_AA)
    if text:
        anchor = (int(uv[:, 0].min()), max(int(uv[:, 1].min()) - 3, LABEL_MIN_Y_PX))
        cv2.putText(image, text, anchor, cv2.FONT_HERSHEY_SIMPLEX, LABEL_FONT_SCALE, colour, 1,
                    cv2.LINE_AA)  # fmt: skip
    return True


def plot_footprint(axes: Any, corners: np.ndarray, colour: str, text: str | None = None) -> None:
    """One box's footprint ((8, 3) rect m corners) in bird's-eye axes, with text at a corner."""
    footprint = corners[list(FOOTPRINT_CORNERS)]
    axes.plot(footprint[:, 0], footprint[:, 2], color=colour, linewidth=1.1)
    if text:
        axes.text(corners[0, 0], corners[0, 2], text, fontsize=6, color=colour)


def frame_birds_eye_axes(axes: Any, title: str) -> None:
    """Bird's-eye axes at BEV_RANGE_M, equal scale, labelled in rect m."""
    axes.set_xlim(-BEV_RANGE_M / 2, BEV_RANGE_M / 2)
    axes.set_ylim(0, BEV_RANGE_M)
    axes.set_aspect("equal")
    axes.set_xlabel("rect x (m, right)")
    axes.set_ylabel("rect z (m, forward)")
    axes.set_title(title)
