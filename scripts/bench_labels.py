"""Time the label stages (uvd boxes, 3D-RPN targets, occupancy) on the real KITTI sample frames.

Usage: .venv/bin/python scripts/bench_labels.py [--repeats N]

One core: the BLAS thread variables are set before numpy loads. For each real frame, and for the
same frame with its labels replaced by ten Cars at typical KITTI distances (the budget case), it
prints the median over repeated runs of each stage in ms, with stages.lidar_disparity's map as
the LiDAR input (not timed); the anchor search tables, built once per calibration and cached,
are timed on their own (cold) and left out of the medians.
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.config import PipelineConfig  # noqa: E402
from pipeline.geometry import anchors  # noqa: E402
from pipeline.geometry.boxes3d import (  # noqa: E402
    alpha_from_rotation_y,
    box_corners,
    clip_boxes_2d,
    projected_boxes_2d,
)
from pipeline.io.frame import Frame  # noqa: E402
from pipeline.io.kitti import FrameRef, read_frame  # noqa: E402
from pipeline.io.labels import ObjectLabels  # noqa: E402
from pipeline.testdata import SAMPLE_KITTI_OBJECT  # noqa: E402
from stages import lidar_disparity, occupancy, rpn_targets, uvd_boxes  # noqa: E402

KITTI_OBJECT = SAMPLE_KITTI_OBJECT
FRAME_IDS = ("000000", "000001", "000002")
#: Ten Cars, (x m, z m, rotation_y rad) in rect coordinates on a road 1.65 m below camera 0.
TEN_CARS = ((-3.5, 8.0, 1.6), (3.0, 11.0, -1.5), (-6.0, 15.0, 0.2), (1.5, 19.0, 1.5),
            (-4.0, 24.0, -1.6), (6.5, 28.0, 3.0), (-1.0, 33.0, 1.6), (-8.0, 38.0, 0.9),
            (4.0, 45.0, -1.5), (0.5, 55.0, 1.6))  # fmt: skip
CAR_HWL = (1.53, 1.63, 3.88)
ROAD_Y_M = 1.65
STAGES = (("uvd_boxes", uvd_boxes), ("rpn_targets", rpn_targets), ("occupancy", occupancy))


def real_frame(frame_id: str) -> Frame:
    """The real KITTI training frame, read as the pipeline reads it (no right image here)."""
    ref = FrameRef(KITTI_OBJECT, "training", frame_id, "training")
    return read_frame(ref, allow_missing_right=True)


def ten_car_labels(frame: Frame) -> ObjectLabels:
    """Ten fully visible Cars (TEN_CARS) with 2D boxes from their projected corners."""
    count = len(TEN_CARS)
    x, z, rotation_y = (np.array(column) for column in zip(*TEN_CARS, strict=True))
    location = np.stack([x, np.full(count, ROAD_Y_M), z], axis=1)
    dimensions = np.tile(CAR_HWL, (count, 1))
    corners = box_corners(dimensions, location, rotation_y)
    bbox = clip_boxes_2d(projected_boxes_2d(frame.calib, corners), frame.width, frame.height)
    return ObjectLabels(("Car",) * count, np.zeros(count), np.zeros(count, np.int8),
                        alpha_from_rotation_y(rotation_y, location), bbox, dimensions, location,
                        rotation_y)  # fmt: skip


def time_stages(frame: Frame, config: PipelineConfig, repeats: int) -> dict[str, float]:
    """Median ms per stage over `repeats` runs (after one warm-up run), and their total."""
    key = lidar_disparity.LIDAR_PIXELS_KEY
    upstream = {key: lidar_disparity.run(frame, config, {})[key]}
    times: dict[str, list[float]] = {name: [] for name, _ in STAGES}
    for repeat in range(repeats + 1):
        results = dict(upstream)
        for name, stage in STAGES:
            start = time.perf_counter()
            results.update(stage.run(frame, config, results))
            if repeat:
                times[name].append((time.perf_counter() - start) * 1e3)
    medians = {name: statistics.median(values) for name, values in times.items()}
    medians["total"] = sum(medians.values())
    return medians


def time_search_tables(frame: Frame, config: PipelineConfig) -> float:
    """ms to build the anchor search tables of the frame's calibration from an empty cache."""
    anchors._REACH_CACHE.clear()
    grid = anchors.AnchorGrid.for_image(frame.calib, frame.height, frame.width, config)
    start = time.perf_counter()
    grid.valid_columns(0)
    return (time.perf_counter() - start) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    config = PipelineConfig()
    print(f"{'frame':<16}{'objects':>8}" + "".join(f"{n:>13}" for n, _ in STAGES) + f"{'total':>9}")
    for frame_id in FRAME_IDS:
        frame = real_frame(frame_id)
        tables_ms = time_search_tables(frame, config)
        ten_cars = replace(frame, labels=ten_car_labels(frame))
        for name, case in ((frame_id, frame), (f"{frame_id}+10 cars", ten_cars)):
            medians = time_stages(case, config, args.repeats)
            cells = "".join(f"{medians[n]:>13.2f}" for n, _ in STAGES)
            print(f"{name:<16}{len(case.labels):>8}{cells}{medians['total']:>9.2f}")
        print(f"{'':<16}search tables of this calibration, built once: {tables_ms:.1f} ms")
    print("ms per frame, median; one core")


if __name__ == "__main__":
    main()
