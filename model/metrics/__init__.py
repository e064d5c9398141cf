"""Evaluation metrics as pure numpy functions; the command line is model.evaluation.score_files.

- depth: Eigen et al.'s depth metrics, from depth or from disparity with the frame's calibration.
- disparity: end-point error and KITTI 2015's D1 over pixels with ground truth.
- rotated_iou: image, bird's-eye (rotated rectangles, exact clipping) and 3D box overlaps.
- detections: KITTI result files (label lines with a score).
- kitti_ap: KITTI object AP40 / AP11 and AOS to the devkit's definitions.
"""
