"""`make bench-peers`: our whole pipeline beside the disparity-only scripts others use.

Same frames (the shared real stereo frame repeated), same process, one core, in alternating
rounds so that a busy machine slows all of them alike; ratios are taken within a round and the
median round is reported. A first round warms each contender up (one-time costs of a process,
which a dataset's thousands of frames amortise, as `make bench` does for its end-to-end runs); its
ratio is printed beside, not ranked. Each is timed from the files on disk to its output on disk:
- ours: `python -m pipeline run` with one worker: every stage (LiDAR disparity PNG, points in
  boxes, (u, v, d) boxes, 3D-RPN targets, occupancy), Parquet shards written and fsynced.
- pseudo-LiDAR style: our own code written the way pseudo-LiDAR's preprocessing/generate_disp.py
  does it (its kitti_util.Calibration parsing, the image decoded for its size, every point
  projected velodyne -> rect -> image in homogeneous float64, the field-of-view mask with
  x > 2 m, depth per rounded pixel, disparity f_u * 0.54 / depth, a float64 .npy per frame).
  Its per-point Python loop that fills the depth map is vectorised here (last point wins, as in
  the loop), which only makes it faster.
- per-point loop: a Python loop over the points of the scan, of the kind common scripts use,
  writing a float32 .npy (a few frames only: it is slow).
Writes bench_peers.json and prints the table.
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # one core for every contender

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

PROJECT_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT_ROOT))

from pipeline.config import PipelineConfig  # noqa: E402
from pipeline.engine import RunOptions, run_pipeline  # noqa: E402
from pipeline.io.kitti import discover_frames  # noqa: E402
from pipeline.testdata import SAMPLE_KITTI_OBJECT, make_stereo_dataset  # noqa: E402
from scripts.bench import machine  # noqa: E402

#: pseudo-LiDAR's generate_disp.py: its hard-coded baseline (m), and its field-of-view test keeps
#: velodyne x > this (m).
PSEUDO_LIDAR_BASELINE_M = 0.54
PSEUDO_LIDAR_MIN_X_M = 2.0
#: Frames the per-point loop runs on per round (about 0.4 s a frame).
LOOP_FRAMES = 3
ROUNDS = 3
#: Target of issue 13: our whole pipeline at least this many times the disparity-only pace.
TARGET_RATIO = 1.5


class PseudoLidarCalibration:
    """kitti_util.Calibration as pseudo-LiDAR uses it: P (P2), V2C, R0 and f_u from the file."""

    def __init__(self, path: Path) -> None:
        data = {}
        for line in path.read_text().splitlines():
            if ":" in line:
                key, value = line.split(":", 1)
                data[key] = np.array([float(x) for x in value.split()])
        self.P = data["P2"].reshape(3, 4)
        self.V2C = data["Tr_velo_to_cam"].reshape(3, 4)
        self.C2V = _inverse_rigid(self.V2C)
        self.R0 = data["R0_rect"].reshape(3, 3)
        self.f_u = self.P[0, 0]

    @staticmethod
    def cart2hom(points: np.ndarray) -> np.ndarray:
        return np.hstack((points, np.ones((points.shape[0], 1))))

    def project_velo_to_rect(self, velo: np.ndarray) -> np.ndarray:
        ref = np.dot(self.cart2hom(velo), np.transpose(self.V2C))
        return np.transpose(np.dot(self.R0, np.transpose(ref)))

    def project_velo_to_image(self, velo: np.ndarray) -> np.ndarray:
        image = np.dot(self.cart2hom(self.project_velo_to_rect(velo)), np.transpose(self.P))
        image[:, 0] /= image[:, 2]
        image[:, 1] /= image[:, 2]
        return image[:, 0:2]


def _inverse_rigid(transform: np.ndarray) -> np.ndarray:
    inverse = np.zeros_like(transform)
    inverse[0:3, 0:3] = np.transpose(transform[0:3, 0:3])
    inverse[0:3, 3] = np.dot(-np.transpose(transform[0:3, 0:3]), transform[0:3, 3])
    return inverse


def pseudo_lidar_disparity(
    velo: np.ndarray, height: int, width: int, calib: PseudoLidarCalibration
) -> np.ndarray:
    """generate_dispariy_from_velo: (H, W) float64 disparity px, f_u * 0.54 / depth (-1 depth
    where no point, so negative there)."""
    pts_2d = calib.project_velo_to_image(velo)
    fov = (pts_2d[:, 0] < width - 1) & (pts_2d[:, 0] >= 0)
    fov &= (pts_2d[:, 1] < height - 1) & (pts_2d[:, 1] >= 0)
    fov &= velo[:, 0] > PSEUDO_LIDAR_MIN_X_M
    rect = calib.project_velo_to_rect(velo[fov])
    pixels = np.round(pts_2d[fov]).astype(int)
    depth = np.zeros((height, width)) - 1
    depth[pixels[:, 1], pixels[:, 0]] = rect[:, 2]  # the script's loop, vectorised
    return (calib.f_u * PSEUDO_LIDAR_BASELINE_M) / depth


def run_pseudo_lidar(data: Path, out: Path) -> int:
    """generate_disp.py's main loop over training/: returns the frames written."""
    training = data / "training"
    names = sorted(p.stem for p in (training / "velodyne").glob("*.bin"))
    for name in names:
        calib = PseudoLidarCalibration(training / "calib" / f"{name}.txt")
        velo = np.fromfile(training / "velodyne" / f"{name}.bin", dtype=np.float32)
        velo = velo.reshape((-1, 4))[:, :3]
        image = cv2.imread(str(training / "image_2" / f"{name}.png"))
        height, width = image.shape[:2]
        np.save(out / name, pseudo_lidar_disparity(velo, height, width, calib))
    return len(names)


def loop_disparity(points: np.ndarray, calib: PseudoLidarCalibration, width: int, height: int):
    """One point at a time, the last one on a pixel wins: (H, W) float32 disparity px."""
    velo_to_rect = np.eye(4)
    velo_to_rect[:3, :3] = calib.R0
    velo_to_rect = velo_to_rect @ np.vstack([calib.V2C, [0, 0, 0, 1]])
    image = np.zeros((height, width), dtype=np.float32)
    baseline_px = calib.f_u * PSEUDO_LIDAR_BASELINE_M
    for x, y, z in points:
        rect = velo_to_rect @ np.array([x, y, z, 1.0])
        if rect[2] <= 0:
            continue
        left = calib.P @ rect
        u, v = left[0] / left[2], left[1] / left[2]
        col, row = int(round(u)), int(round(v))
        if 0 <= col < width and 0 <= row < height:
            image[row, col] = baseline_px / rect[2]
    return image


def run_loop(data: Path, out: Path, frames: int) -> int:
    training = data / "training"
    names = sorted(p.stem for p in (training / "velodyne").glob("*.bin"))[:frames]
    for name in names:
        calib = PseudoLidarCalibration(training / "calib" / f"{name}.txt")
        velo = np.fromfile(training / "velodyne" / f"{name}.bin", dtype=np.float32)
        image = cv2.imread(str(training / "image_2" / f"{name}.png"))
        height, width = image.shape[:2]
        np.save(out / name, loop_disparity(velo.reshape(-1, 4)[:, :3], calib, width, height))
    return len(names)


def run_ours(data: Path, out: Path) -> int:
    summary = run_pipeline(discover_frames(data), out, PipelineConfig(),
                           RunOptions(workers=1, progress=False))  # fmt: skip
    return summary.frames_done


def _rate(run: Callable[[Path], int], work: Path) -> float:
    """Frames per second of one run into a fresh folder (removed afterwards)."""
    out = Path(tempfile.mkdtemp(dir=work))
    try:
        start = time.perf_counter()
        frames = run(out)
        return frames / (time.perf_counter() - start)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=60, help="repeated real frames")
    parser.add_argument("--rounds", type=int, default=ROUNDS)
    parser.add_argument("--json", default="bench_peers.json")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-peers-"))
    try:
        data = make_stereo_dataset(SAMPLE_KITTI_OBJECT, work / "real", args.frames)
        contenders = {
            "ours_all_stages": lambda out: run_ours(data, out),
            "pseudo_lidar_disparity_only": lambda out: run_pseudo_lidar(data, out),
            "per_point_loop": lambda out: run_loop(data, out, LOOP_FRAMES),
        }
        # A first round pays each contender's one-time costs in this process (ours: pyarrow's
        # first conversion importing pandas, the 3D-RPN's search tables): reported, not ranked.
        cold = {name: _rate(run, work) for name, run in contenders.items()}
        rounds = [{name: _rate(run, work) for name, run in contenders.items()}
                  for _ in range(args.rounds)]  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ratios = {
        "ours_vs_pseudo_lidar": [r["ours_all_stages"] / r["pseudo_lidar_disparity_only"]
                                 for r in rounds],
        "ours_vs_per_point_loop": [r["ours_all_stages"] / r["per_point_loop"] for r in rounds],
    }  # fmt: skip
    report = {
        "machine": machine(),
        "frames": args.frames,
        "loop_frames": LOOP_FRAMES,
        "cold_round": cold,
        "cold_ratio_vs_pseudo_lidar": cold["ours_all_stages"] / cold["pseudo_lidar_disparity_only"],
        "rounds": rounds,
        "frames_per_second": {n: statistics.median(r[n] for r in rounds) for n in rounds[0]},
        "ratios": {n: statistics.median(v) for n, v in ratios.items()},
        "ratio_range": {n: [min(v), max(v)] for n, v in ratios.items()},
    }
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print_report(report)


def print_report(report: dict) -> None:
    print(f"machine: {report['machine']}")
    print(f"\n{report['frames']} real frames, one core, medians of {len(report['rounds'])} rounds")
    for name, rate in report["frames_per_second"].items():
        print(f"  {name:<30}{rate:>9.1f} frames/s")
    ours = report["ratios"]["ours_vs_pseudo_lidar"]
    low, high = report["ratio_range"]["ours_vs_pseudo_lidar"]
    verdict = "met" if ours >= TARGET_RATIO else "NOT met"
    cold = report["cold_ratio_vs_pseudo_lidar"]
    print(f"\nours (every stage) / pseudo-LiDAR style (disparity only): {ours:.2f}x "
          f"(rounds {low:.2f}-{high:.2f}; target {TARGET_RATIO}x: {verdict}; "
          f"first round in the process, not ranked: {cold:.2f}x)")  # fmt: skip
    loop = report["ratios"]["ours_vs_per_point_loop"]
    print(f"ours (every stage) / per-point loop (disparity only):     {loop:.0f}x")


if __name__ == "__main__":
    main()
