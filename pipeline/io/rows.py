"""Assemble one shard row from a frame and its stages' outputs (see pipeline.io.frame's
contract): the frame's own columns (calibration keys its layout lacks as null, dense ground truth)
and every stage column."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.geometry.calibration import CALIBRATION_SHAPES, Calibration
from pipeline.io.frame import Frame
from pipeline.io.labels import ObjectLabels

OBJECT_PREFIX = "objects."
IN_MEMORY_PREFIX = "_"


def _plain(value: Any) -> Any:
    """numpy scalars and arrays -> Python values pyarrow converts without guessing (an object's
    fields: a few values each)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def label_objects(frame: Frame) -> list[dict[str, Any]]:
    """The frame's label_2 objects as dicts of every field as written, in file order."""
    labels = frame.labels
    return [
        {
            "type": labels.type[n],
            "truncated": float(labels.truncated[n]),
            "occluded": int(labels.occluded[n]),
            "alpha": float(labels.alpha[n]),
            "bbox": labels.bbox[n].tolist(),
            "dimensions": labels.dimensions[n].tolist(),
            "location": labels.location[n].tolist(),
            "rotation_y": float(labels.rotation_y[n]),
        }
        for n in range(len(labels))
    ]


def frame_row(frame: Frame, outputs: Mapping[str, Any]) -> dict[str, Any]:
    """Frame + stage outputs -> a dict of shard columns (in-memory values left out); a stage's
    numpy arrays stay arrays (pipeline.io.shards.column_array), everything else is plain Python."""
    calib = frame.calib
    row: dict[str, Any] = {
        "frame_id": frame.frame_id,
        "split": frame.split,
        "source": frame.source,
        "dataset": frame.dataset,
        "left_png": frame.left_png,
        "right_png": frame.right_png,
        "width": frame.width,
        "height": frame.height,
        **{
            key: None
            if key in frame.missing_calibration
            else getattr(calib, key).reshape(-1).tolist()
            for key in CALIBRATION_SHAPES
        },
        "fu": calib.fu,
        "fv": calib.fv,
        "cu": calib.cu,
        "cv": calib.cv,
        "baseline": calib.baseline,
        "disparity_dense_png": frame.disparity_dense_png,
        "num_dense_pixels": frame.num_dense_pixels,
        "num_dense_dropped": frame.num_dense_dropped,
    }
    objects = label_objects(frame)
    for key, value in outputs.items():
        if key.startswith(IN_MEMORY_PREFIX):
            continue
        if key.startswith(OBJECT_PREFIX):
            name = key[len(OBJECT_PREFIX) :]
            if len(value) != len(objects):
                raise ValueError(f"stage output {key} has {len(value)} rows for {len(objects)}")
            for obj, item in zip(objects, value, strict=True):
                obj[name] = _plain(item)
        elif isinstance(value, np.ndarray):
            row[key] = value  # the shard writer converts whole columns of arrays at once
        else:
            row[key] = _plain(value)
    row["objects"] = objects
    return row


def calibration_from_row(row: Mapping[str, Any]) -> Calibration:
    """The exact Calibration of a shard row (the inverse of what frame_row stores).

    Matrices stored as null (a layout without grey cameras, LiDAR or IMU) get the placeholders
    the reader held in memory (Calibration.from_projections): P0 = P2, P1 = P3, identity
    transforms.
    """
    P2 = np.asarray(row["P2"], dtype=np.float64).reshape(3, 4)
    P3 = np.asarray(row["P3"], dtype=np.float64).reshape(3, 4)
    placeholders = Calibration.from_projections(P2, P3)
    matrices = {
        key: getattr(placeholders, key)
        if row[key] is None
        else np.asarray(row[key], dtype=np.float64).reshape(shape)
        for key, shape in CALIBRATION_SHAPES.items()
    }
    return Calibration(**matrices)


def labels_from_objects(objects: list[dict[str, Any]]) -> ObjectLabels:
    """A shard row's objects -> ObjectLabels (the inverse of label_objects)."""
    if not objects:
        return ObjectLabels.empty()
    return ObjectLabels(
        type=tuple(o["type"] for o in objects),
        truncated=np.array([o["truncated"] for o in objects], dtype=np.float64),
        occluded=np.array([o["occluded"] for o in objects], dtype=np.int8),
        alpha=np.array([o["alpha"] for o in objects], dtype=np.float64),
        bbox=np.array([o["bbox"] for o in objects], dtype=np.float64).reshape(-1, 4),
        dimensions=np.array([o["dimensions"] for o in objects], dtype=np.float64).reshape(-1, 3),
        location=np.array([o["location"] for o in objects], dtype=np.float64).reshape(-1, 3),
        rotation_y=np.array([o["rotation_y"] for o in objects], dtype=np.float64),
    )
