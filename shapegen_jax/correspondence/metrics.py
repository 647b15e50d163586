"""What the correspondence benchmark measures: point errors, part transfer, balanced
accuracy, and their summaries per method (runs/eval_correspondence.py)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.sources import ShapeRecord

# Errors are also reported as if S_j were this large (its largest extent), metres.
REFERENCE_SIZE = 0.10
SUMMARY_KEYS = ("kp_err_mm_mean", "kp_err_mm_median", "kp_err_pct_mean", "kp_err_mm_10cm_mean",
                "dense_err_mm_mean", "dense_err_pct_mean", "dense_err_mm_10cm_mean",
                "part_correct_rate", "dense_part_correct_rate", "seconds", "seconds_plug",
                "num_pairs")



def point_errors(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean errors [N] (units of the inputs) of predicted [N, 3] vs truth [N, 3]."""
    predicted, truth = np.asarray(predicted, np.float64), np.asarray(truth, np.float64)
    if predicted.shape != truth.shape:
        raise ConfigError(f"point_errors: shapes differ, {predicted.shape} vs {truth.shape}")
    return np.linalg.norm(predicted - truth, axis=-1)


def part_correct(predicted_parts: np.ndarray, truth_parts: np.ndarray) -> np.ndarray:
    """Whether each point landed on its GT part: [N] bool."""
    return np.asarray(predicted_parts) == np.asarray(truth_parts)


def balanced_accuracy(predicted: np.ndarray, truth: np.ndarray,
                      labels: Sequence[int] | None = None) -> tuple[float, dict[int, float]]:
    """Mean over labels of the share of a label's points predicted as that label.

    predicted, truth: [N] int. labels: the labels to average over; None: those in truth
    (a label with no true point has no accuracy and is skipped).
    Returns (balanced accuracy, {label: accuracy}).
    """
    predicted, truth = np.asarray(predicted), np.asarray(truth)
    labels = sorted(set(truth.tolist())) if labels is None else list(labels)
    return _per_label_mean(predicted == truth, truth, labels, "balanced_accuracy")


def _per_label_mean(correct: np.ndarray, truth: np.ndarray, labels: Sequence[int],
                    name: str) -> tuple[float, dict[int, float]]:
    """(mean over labels of the share of a label's points that are correct, {label:
    share}); a label with no true point is skipped."""
    per_label = {int(k): float(np.mean(correct[truth == k])) for k in labels
                 if np.any(truth == k)}
    if not per_label:
        raise ConfigError(f"{name}: no point carries any of the labels")
    return float(np.mean(list(per_label.values()))), per_label


def shared_surface_accuracy(truth: np.ndarray, target_parts: np.ndarray,
                            labels: Sequence[int]) -> tuple[float, dict[int, float]]:
    """Balanced part transfer where the target's parts share a surface: a point counts
    as transferred when its true part is among the parts its image lies on
    (target_parts, PreparedShape.near_parts on the target). Averaged per truth label.

    truth: [N] int, the part of each point's own face on the source; target_parts:
    [N, P] bool. Returns (balanced accuracy, {label: accuracy}) as balanced_accuracy.
    The source keeps one label per point, so a point where the source's parts overlap
    does not count for either part.
    """
    truth = np.asarray(truth)
    correct = np.asarray(target_parts)[np.arange(len(truth)), truth]
    return _per_label_mean(correct, truth, labels, "shared_surface_accuracy")


def bbox_diagonal(record: ShapeRecord) -> float:
    """Length of the bounding-box diagonal of a shape, metres."""
    return float(np.linalg.norm(np.asarray(record.mesh.extents)))


@dataclasses.dataclass
class PairResult:
    """One method on one pair (S_a, S_j).

    Attributes:
      kp_err: [K] keypoint errors, metres. dense_err: [D] dense errors, metres.
      kp_part_ok, dense_part_ok: [K], [D] bool. diag, size: S_j's bbox diagonal and
      largest extent, metres. seconds: wall time of the mapping.
    """

    category: str
    source: str
    target: str
    method: str
    kp_err: np.ndarray
    dense_err: np.ndarray
    kp_part_ok: np.ndarray
    dense_part_ok: np.ndarray
    diag: float
    size: float
    seconds: float


def pair_ground_truth(shape_a: procedural.ProceduralShape, shape_b: procedural.ProceduralShape,
                      num_dense: int, seed: int) -> dict:
    """Queries on S_a and their GT partners on S_b: on-surface keypoints first, then
    `num_dense` parametric points. Returns {names [K], queries [K + D, 3],
    truth [K + D, 3]} in metres."""
    names = [k for k in shape_a.on_surface_keypoints if k in shape_b.on_surface_keypoints]
    points_a, points_b, _, _ = procedural.sample_corresponding_points(
        shape_a, shape_b, num_dense, seed=seed)
    queries = np.concatenate([np.stack([shape_a.keypoints[k] for k in names]), points_a])
    truth = np.concatenate([np.stack([shape_b.keypoints[k] for k in names]), points_b])
    return {"names": names, "queries": queries, "truth": truth}


def summarize(results: Sequence[PairResult], plug_seconds: float = 0.0) -> dict:
    """Means over pairs and points of one method's results (one or more categories).

    plug_seconds: time spent plugging the sources (shapegen variants), added to the
    mapping time in "seconds". No results: every value is None."""
    if not results:
        return dict.fromkeys(SUMMARY_KEYS)
    kp = np.concatenate([r.kp_err for r in results])
    kp_pct = np.concatenate([100.0 * r.kp_err / r.diag for r in results])
    kp_10cm = np.concatenate([r.kp_err * REFERENCE_SIZE / r.size for r in results])
    dense = np.concatenate([r.dense_err for r in results])
    dense_pct = np.concatenate([100.0 * r.dense_err / r.diag for r in results])
    return {
        "kp_err_mm_mean": 1000.0 * float(kp.mean()),
        "kp_err_mm_median": 1000.0 * float(np.median(kp)),
        "kp_err_pct_mean": float(kp_pct.mean()),
        "kp_err_mm_10cm_mean": 1000.0 * float(kp_10cm.mean()),
        "dense_err_mm_mean": 1000.0 * float(dense.mean()),
        "dense_err_pct_mean": float(dense_pct.mean()),
        "dense_err_mm_10cm_mean": 1000.0 * float(np.concatenate(
            [r.dense_err * REFERENCE_SIZE / r.size for r in results]).mean()),
        "part_correct_rate": float(np.concatenate([r.kp_part_ok for r in results]).mean()),
        "dense_part_correct_rate": float(np.concatenate([r.dense_part_ok
                                                         for r in results]).mean()),
        "seconds": float(sum(r.seconds for r in results)) + plug_seconds,
        "seconds_plug": plug_seconds,
        "num_pairs": len(results),
    }


def per_keypoint(results: Sequence[PairResult], names: Sequence[str]) -> dict:
    """Mean keypoint error per keypoint name: {name: {mm, pct, part_correct_rate}}."""
    errors = np.stack([r.kp_err for r in results])  # [pairs, K]
    pct = np.stack([100.0 * r.kp_err / r.diag for r in results])
    ok = np.stack([r.kp_part_ok for r in results])
    return {name: {"mm": 1000.0 * float(errors[:, k].mean()), "pct": float(pct[:, k].mean()),
                   "part_correct_rate": float(ok[:, k].mean())}
            for k, name in enumerate(names)}
