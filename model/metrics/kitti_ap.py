"""KITTI object AP to the definitions of the devkit's cpp/evaluate_object.cpp, vectorised.

For each class and minimum overlap, metric ("2d" image boxes, "bev" footprints, "3d" boxes; "aos"
on the 2d matching) and level (easy, moderate, hard), as the devkit does:
1. Ground truth counts (ignored_gt 0) when it is of the class and meets the level's rules
   (pipeline.io.labels DIFFICULTY_*, cumulative); it is ignored (1) when of the class but failing
   them, or of the neutral class (Van for Car, Person_sitting for Pedestrian); otherwise it plays
   no part (-1). n_gt, the recall denominator, counts the 0s.
2. A detection is ignored (1) when its image box is less tall than the level's minimum, whatever
   its class (the devkit's order of tests); otherwise it is of the class (0) or plays no part (-1).
3. Score pass: each ground truth in file order takes, among the unassigned detections that play
   a part with overlap > min_overlap (strict), the one of highest score; the scores of true
   positives (both 0) feed getThresholds, which keeps at most 41 so recall steps by about 1/40.
4. At each threshold, detections scoring below it are dropped and the matching is redone, each
   ground truth taking the unassigned class detection of largest overlap (an ignored one only if
   there is none): a true positive when both count, nothing when either is ignored. False
   positives are the unassigned class detections, less those whose image box lies more than
   min_overlap inside a DontCare region (intersection over detection area). This applies to "2d"
   and "aos" only: DontCare rows carry filler 3D boxes at -1000 m, so the devkit's bird's-eye and
   3D overlaps with them are 0.
5. precision = TP / (TP + FP) and aos = sum over TP of (1 + cos(alpha_gt - alpha_det)) / 2 over
   TP + FP, at 41 entries (0 past the last threshold), made non-increasing from the right;
   AP40 = mean of entries 1..40 (official since 2019), AP11 = mean of entries 0, 4, ..., 40.
   With fewer than 41 counted ground truths there are fewer than 41 thresholds, so even perfect
   detections score below 100 on AP40: the devkit's behaviour, kept.

The matchings are greedy per ground truth within a frame; frames are independent, so the k-th
candidate ground truth of every frame is matched at once, for all thresholds together.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from model.metrics.detections import ScoredLabels
from model.metrics.rotated_iou import bev_and_3d_iou_pairs, boxes_from_labels, image_overlap_pairs
from pipeline.io.labels import DIFFICULTY_MIN_HEIGHT, DONT_CARE, ObjectLabels

#: Minimum overlaps per class (image, bird's-eye and 3D alike, strict greater-than): the first is
#: reported under the class name, any further one as "Class@overlap" (Car@0.5, as stereo papers).
CLASS_OVERLAPS: dict[str, tuple[float, ...]] = {
    "Car": (0.7, 0.5),
    "Pedestrian": (0.5,),
    "Cyclist": (0.5,),
}
DEFAULT_CLASSES = ("Car", "Pedestrian", "Cyclist")
#: Ground-truth classes that are neither true nor false positives for a class.
NEUTRAL_CLASSES: dict[str, tuple[str, ...]] = {"Car": ("Van",), "Pedestrian": ("Person_sitting",)}
METRICS = ("2d", "bev", "3d", "aos")
LEVELS = ("easy", "moderate", "hard")
#: Recall sampling of the devkit: 41 precision entries, recall 0, 1/40, ..., 1.
N_SAMPLE_PTS = 41
AP40_ENTRIES = np.arange(1, N_SAMPLE_PTS)
AP11_ENTRIES = np.arange(0, N_SAMPLE_PTS, 4)
#: An alpha of -10 in a result file means "no orientation": the devkit then skips AOS.
INVALID_ALPHA = -10.0
#: Pairs of ground truth and detection whose overlaps are computed at once (bounds memory).
_CHUNK_PAIRS = 1 << 18
#: Preference key offset that ranks ignored detections after every class detection.
_IGNORED_DETECTION_RANK = 10.0

#: {name: {metric: {"AP40": [easy, moderate, hard], "AP11": [...]}}}, percent; None where a
#: level has no counted ground truth (or for aos, when detections carry no orientation).
KittiResults = dict[str, dict[str, dict[str, list]]]


@dataclass(frozen=True, eq=False)
class _Objects:
    """Objects of all frames, concatenated in frame then file order."""

    frame: np.ndarray  # (N,) int64 index of the frame
    type: np.ndarray  # (N,) str class names
    bbox: np.ndarray  # (N, 4) float64 px (x1, y1, x2, y2) in image 2
    boxes: np.ndarray  # (N, 7) float64 (x, y, z, h, w, l, rotation_y) rect m / rad
    alpha: np.ndarray  # (N,) float64 rad
    difficulty: np.ndarray  # (N,) int8 devkit level, -1 in none
    score: np.ndarray  # (N,) float64 (zeros for ground truth)

    @classmethod
    def concatenate(cls, frames: Sequence[ObjectLabels], scores: Sequence[np.ndarray]) -> _Objects:
        counts = [len(labels) for labels in frames]
        return cls(
            frame=np.repeat(np.arange(len(frames)), counts),
            type=np.array([t for labels in frames for t in labels.type], dtype=object),
            bbox=np.concatenate([labels.bbox for labels in frames] + [np.zeros((0, 4))]),
            boxes=np.concatenate([boxes_from_labels(f) for f in frames] + [np.zeros((0, 7))]),
            alpha=np.concatenate([labels.alpha for labels in frames] + [np.zeros(0)]),
            difficulty=np.concatenate([f.difficulty() for f in frames] + [np.zeros(0, np.int8)]),
            score=np.concatenate([*scores, np.zeros(0)]),
        )

    def take(self, index: np.ndarray) -> _Objects:
        return _Objects(*(getattr(self, name)[index] for name in self.__dataclass_fields__))


def _same_frame_pairs(frame_a: np.ndarray, frame_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """frame indices (A,), (B,), each sorted -> (P,) int64 indices into a and b of every pair
    in one frame."""
    frames = int(max(frame_a.max(initial=-1), frame_b.max(initial=-1))) + 1
    count_a = np.bincount(frame_a, minlength=frames)
    count_b = np.bincount(frame_b, minlength=frames)
    start_a = np.cumsum(count_a) - count_a
    start_b = np.cumsum(count_b) - count_b
    per_frame = count_a * count_b
    frame = np.repeat(np.arange(frames), per_frame)
    local = np.arange(per_frame.sum()) - np.repeat(np.cumsum(per_frame) - per_frame, per_frame)
    return start_a[frame] + local // count_b[frame], start_b[frame] + local % count_b[frame]


@dataclass(frozen=True, eq=False)
class _Pairs:
    """Pairs of a ground truth and a detection of the same frame, with their overlap."""

    gt: np.ndarray  # (P,) int64 index into the ground truth
    det: np.ndarray  # (P,) int64 index into the detections
    overlap: np.ndarray  # (P,) float64

    def where(self, keep: np.ndarray) -> _Pairs:
        return _Pairs(self.gt[keep], self.det[keep], self.overlap[keep])

    @classmethod
    def concatenate(cls, parts: Sequence[_Pairs]) -> _Pairs:
        return cls(
            np.concatenate([p.gt for p in parts] + [np.zeros(0, np.int64)]),
            np.concatenate([p.det for p in parts] + [np.zeros(0, np.int64)]),
            np.concatenate([p.overlap for p in parts] + [np.zeros(0)]),
        )


def _candidate_pairs(gt: _Objects, det: _Objects, lowest_overlap: float) -> dict[str, _Pairs]:
    """{metric: pairs with overlap > lowest_overlap} for the "2d", "bev" and "3d" overlaps."""
    gi, di = _same_frame_pairs(gt.frame, det.frame)
    radius_gt = np.hypot(gt.boxes[:, 4], gt.boxes[:, 5]) / 2
    radius_det = np.hypot(det.boxes[:, 4], det.boxes[:, 5]) / 2
    found: dict[str, list[_Pairs]] = {metric: [] for metric in ("2d", "bev", "3d")}
    for lo in range(0, len(gi), _CHUNK_PAIRS):
        g, d = gi[lo : lo + _CHUNK_PAIRS], di[lo : lo + _CHUNK_PAIRS]
        overlap = image_overlap_pairs(det.bbox[d], gt.bbox[g])
        keep = overlap > lowest_overlap
        found["2d"].append(_Pairs(g[keep], d[keep], overlap[keep]))
        # Footprints whose circumscribed circles do not meet cannot overlap.
        offset = det.boxes[d][:, [0, 2]] - gt.boxes[g][:, [0, 2]]
        near = np.hypot(offset[:, 0], offset[:, 1]) < radius_gt[g] + radius_det[d]
        g, d = g[near], d[near]
        bev, box = bev_and_3d_iou_pairs(det.boxes[d], gt.boxes[g])
        for metric, overlap in (("bev", bev), ("3d", box)):
            keep = overlap > lowest_overlap
            found[metric].append(_Pairs(g[keep], d[keep], overlap[keep]))
    return {metric: _Pairs.concatenate(parts) for metric, parts in found.items()}


def _dont_care_overlap(dont_care: _Objects, det: _Objects) -> np.ndarray:
    """(D,) float64: the largest share of each detection's image box inside one DontCare box."""
    ci, di = _same_frame_pairs(dont_care.frame, det.frame)
    overlap = image_overlap_pairs(det.bbox[di], dont_care.bbox[ci], over_first=True)
    largest = np.zeros(len(det.frame))
    np.maximum.at(largest, di, overlap)
    return largest


def recall_thresholds(scores: np.ndarray, n_gt: int) -> np.ndarray:
    """True-positive scores (K,) and counted ground truths -> (<= 41,) float64 scores, descending,
    spaced so recall steps by about 1/40 (the devkit's getThresholds, line for line)."""
    ordered = sorted((float(s) for s in scores), reverse=True)
    thresholds: list[float] = []
    current_recall = 0.0
    for i, score in enumerate(ordered):
        last = i == len(ordered) - 1
        left_recall = (i + 1) / n_gt
        right_recall = left_recall if last else (i + 2) / n_gt
        if (right_recall - current_recall) < (current_recall - left_recall) and not last:
            continue
        thresholds.append(score)
        current_recall += 1.0 / (N_SAMPLE_PTS - 1.0)
    return np.array(thresholds, dtype=np.float64)


def _greedy_match(
    pairs: _Pairs, preference: np.ndarray, gt_frame: np.ndarray, det_open: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each ground truth, in frame and file order, takes its first open unassigned detection by
    (preference, detection index); preference (P,) float64, lower first; det_open (T, D) bool per
    threshold row -> chosen (T, P) bool pairs and assigned (T, D) bool detections."""
    rows = det_open.shape[0]
    chosen = np.zeros((rows, len(pairs.gt)), dtype=bool)
    assigned = np.zeros(det_open.shape, dtype=bool)
    if len(pairs.gt) == 0:
        return chosen, assigned
    # The slot of a ground truth: its rank among the candidate ground truths of its frame.
    gts = np.unique(pairs.gt)
    first_in_frame = np.r_[True, gt_frame[gts[1:]] != gt_frame[gts[:-1]]]
    frame_start = np.flatnonzero(first_in_frame)[np.cumsum(first_in_frame) - 1]
    slot = (np.arange(len(gts)) - frame_start)[np.searchsorted(gts, pairs.gt)]
    order = np.lexsort((pairs.det, preference, pairs.gt, slot))
    bounds = np.searchsorted(slot[order], np.arange(slot.max() + 2))
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        # One ground truth per frame: their detections are disjoint, so all match at once.
        index = order[lo:hi]
        det, gt = pairs.det[index], pairs.gt[index]
        is_open = det_open[:, det] & ~assigned[:, det]  # (T, Pk)
        segment_start = np.flatnonzero(np.r_[True, gt[1:] != gt[:-1]])
        position = np.where(is_open, np.arange(len(index)), len(index))
        first = np.minimum.reduceat(position, segment_start, axis=1)  # (T, Gk)
        row, column = np.nonzero(first < len(index))
        taken = first[row, column]
        chosen[row, index[taken]] = True
        assigned[row, det[taken]] = True
    return chosen, assigned


def _ap(curve: np.ndarray) -> tuple[float, float]:
    """(41,) precision or aos entries -> (AP40, AP11) percent, after the right-to-left maximum."""
    monotone = np.maximum.accumulate(curve[::-1])[::-1]
    ap40 = 100.0 * float(monotone[AP40_ENTRIES].mean())
    ap11 = 100.0 * float(monotone[AP11_ENTRIES].mean())
    return ap40, ap11


def _level_curves(
    gt: _Objects,
    det: _Objects,
    pairs: _Pairs,
    ignored_gt: np.ndarray,
    ignored_det: np.ndarray,
    dont_care: np.ndarray | None,
    with_aos: bool,
) -> tuple[np.ndarray, np.ndarray | None] | None:
    """The (41,) precision and aos entries of one class, overlap, metric and level; ignored_gt
    (G,) and ignored_det (D,) int8 as in the module docstring; dont_care (D,) bool detections
    inside a DontCare region, or None. None when no ground truth counts."""
    n_gt = int(np.count_nonzero(ignored_gt == 0))
    if n_gt == 0:
        return None
    pairs = pairs.where((ignored_gt[pairs.gt] != -1) & (ignored_det[pairs.det] != -1))
    counted = (ignored_gt[pairs.gt] == 0) & (ignored_det[pairs.det] == 0)
    # Score pass: highest score first, every detection open.
    chosen, _ = _greedy_match(
        pairs, -det.score[pairs.det], gt.frame, np.ones((1, len(det.frame)), dtype=bool)
    )
    thresholds = recall_thresholds(det.score[pairs.det[chosen[0] & counted]], n_gt)
    # Precision pass: largest overlap first, class detections before ignored ones.
    preference = np.where(ignored_det[pairs.det] == 1, _IGNORED_DETECTION_RANK, 0.0)
    det_open = det.score[None, :] >= thresholds[:, None]  # (T, D)
    chosen, assigned = _greedy_match(pairs, preference - pairs.overlap, gt.frame, det_open)
    true_positive = chosen & counted  # (T, P)
    tp = true_positive.sum(axis=1)
    unassigned = det_open & ~assigned & (ignored_det == 0)
    if dont_care is not None:
        unassigned &= ~dont_care
    fp = unassigned.sum(axis=1)
    precision = np.zeros(N_SAMPLE_PTS)
    precision[: len(thresholds)] = np.divide(tp, tp + fp, out=np.zeros(len(tp)), where=tp + fp > 0)
    if not with_aos:
        return precision, None
    similarity = (1.0 + np.cos(gt.alpha[pairs.gt] - det.alpha[pairs.det])) / 2.0
    aos = np.zeros(N_SAMPLE_PTS)
    total = (true_positive * similarity).sum(axis=1)
    aos[: len(thresholds)] = np.divide(total, tp + fp, out=np.zeros(len(tp)), where=tp + fp > 0)
    return precision, aos


def _class_results(
    cls: str,
    min_overlap: float,
    gt: _Objects,
    det: _Objects,
    pairs: dict[str, _Pairs],
    dont_care_overlap: np.ndarray,
    with_aos: bool,
) -> dict[str, dict[str, list[float | None]]]:
    """{metric: {"AP40": [easy, moderate, hard], "AP11": [...], "curve": [...]}} of one class and
    overlap; a curve is the level's N_SAMPLE_PTS precision (or aos) entries, at recall 0, 1/40,
    ..., 1, before the right-to-left maximum (None where no ground truth counts)."""
    neutral = NEUTRAL_CLASSES.get(cls, ())
    valid_class = np.where(gt.type == cls, 1, np.where(np.isin(gt.type, neutral), 0, -1))
    det_height = np.abs(det.bbox[:, 3] - det.bbox[:, 1])
    results = {m: {key: [None] * len(LEVELS) for key in ("AP40", "AP11", "curve")} for m in METRICS}
    for level in range(len(LEVELS)):
        meets = (gt.difficulty >= 0) & (gt.difficulty <= level)
        ignored_gt = np.select([(valid_class == 1) & meets, valid_class >= 0], [0, 1], -1)
        ignored_det = np.where(
            det_height < DIFFICULTY_MIN_HEIGHT[level], 1, np.where(det.type == cls, 0, -1)
        )
        for metric in ("2d", "bev", "3d"):
            curves = _level_curves(
                gt,
                det,
                pairs[metric].where(pairs[metric].overlap > min_overlap),
                ignored_gt.astype(np.int8),
                ignored_det.astype(np.int8),
                dont_care_overlap > min_overlap if metric == "2d" else None,
                with_aos and metric == "2d",
            )
            if curves is None:
                continue
            for name, curve in zip((metric, "aos"), curves, strict=True):
                if curve is not None:
                    ap40, ap11 = _ap(curve)
                    results[name]["AP40"][level] = ap40
                    results[name]["AP11"][level] = ap11
                    results[name]["curve"][level] = curve.tolist()
    return results


def result_names(
    classes: Sequence[str], overlaps: Mapping[str, Sequence[float]] = CLASS_OVERLAPS
) -> dict[str, tuple[str, float]]:
    """{results key: (class, minimum overlap)}: the class name for a class's first overlap, then
    "Class@overlap" for the others (Car@0.5)."""
    return {
        (cls if n == 0 else f"{cls}@{overlap:g}"): (cls, overlap)
        for cls in classes
        for n, overlap in enumerate(overlaps[cls])
    }


def evaluate_kitti(
    gt_frames: Mapping[str, ObjectLabels],
    det_frames: Mapping[str, ScoredLabels],
    classes: Sequence[str] = DEFAULT_CLASSES,
    overlaps: Mapping[str, Sequence[float]] = CLASS_OVERLAPS,
) -> KittiResults:
    """gt_frames {frame id: labels}, det_frames {frame id: scored detections} (a frame missing
    means no detections) -> {name: {metric: {"AP40": [e, m, h], "AP11": [e, m, h], "curve":
    [e, m, h]}}}, AP in percent, each curve the (41,) precision entries of _class_results."""
    unknown = sorted(set(det_frames) - set(gt_frames))
    if unknown:
        raise ValueError(f"detections for frames without ground truth: {unknown[:5]}")
    missing = [c for c in classes if c not in overlaps]
    if missing:
        raise ValueError(f"no minimum overlap for class(es) {missing}; known: {list(overlaps)}")
    ids = sorted(gt_frames)
    detections = [det_frames.get(i, ScoredLabels.empty()) for i in ids]
    all_gt = _Objects.concatenate(
        [gt_frames[i] for i in ids], [np.zeros(len(gt_frames[i])) for i in ids]
    )
    det = _Objects.concatenate([d.labels for d in detections], [d.score for d in detections])
    relevant = set(classes).union(*(NEUTRAL_CLASSES.get(c, ()) for c in classes))
    gt = all_gt.take(np.flatnonzero(np.isin(all_gt.type, sorted(relevant))))
    dont_care = all_gt.take(np.flatnonzero(all_gt.type == DONT_CARE))
    lowest = min(min(overlaps[c]) for c in classes) if classes else 1.0
    pairs = _candidate_pairs(gt, det, lowest)
    dont_care_overlap = _dont_care_overlap(dont_care, det)
    with_aos = not np.any(det.alpha == INVALID_ALPHA)
    return {
        name: _class_results(cls, min_overlap, gt, det, pairs, dont_care_overlap, with_aos)
        for name, (cls, min_overlap) in result_names(classes, overlaps).items()
    }
