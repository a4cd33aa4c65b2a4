"""Registration metrics: errors of an estimate, recall under threshold families, correspondence quality."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .transforms import apply, rotation_error_deg, translation_error


@dataclass(frozen=True)
class RecallThresholds:
    """One family of success thresholds; a None bound is not checked.

    Distances are in the units of the data; `scaled` maps them to another unit.
    """

    name: str
    max_rmse: float | None = None
    max_rre_deg: float | None = None
    max_rte: float | None = None

    def scaled(self, scale: float) -> RecallThresholds:
        """The same family with distance bounds multiplied by `scale` (angles unchanged)."""
        return RecallThresholds(
            self.name,
            None if self.max_rmse is None else self.max_rmse * scale,
            self.max_rre_deg,
            None if self.max_rte is None else self.max_rte * scale,
        )

    def success(self, rmse: float, rre_deg: float, rte: float) -> bool:
        checks = [
            (self.max_rmse, rmse),
            (self.max_rre_deg, rre_deg),
            (self.max_rte, rte),
        ]
        return all(bound is None or (np.isfinite(v) and v < bound) for bound, v in checks)


# Standard families, in metres: 3DMatch's RMSE < 0.2 m, the RRE/RTE form used by
# GeoTransformer-era papers on 3DMatch, and KITTI's.
THREEDMATCH_RMSE = RecallThresholds("3dmatch_rmse", max_rmse=0.2)
THREEDMATCH_RRE_RTE = RecallThresholds("rre15_rte0.3", max_rre_deg=15.0, max_rte=0.3)
KITTI_RRE_RTE = RecallThresholds("kitti_rre5_rte2", max_rre_deg=5.0, max_rte=2.0)
DEFAULT_FAMILIES = (THREEDMATCH_RMSE, THREEDMATCH_RRE_RTE, KITTI_RRE_RTE)


def relative_rotation_error(est: np.ndarray, gt: np.ndarray) -> float:
    """RRE in degrees between transforms (4, 4)."""
    return float(rotation_error_deg(est[:3, :3], gt[:3, :3]))


def relative_translation_error(est: np.ndarray, gt: np.ndarray) -> float:
    """RTE between transforms (4, 4), in the units of the points."""
    return float(translation_error(est[:3, 3], gt[:3, 3]))


def registration_rmse(src_points: np.ndarray, est: np.ndarray, gt: np.ndarray) -> float:
    """RMS distance between the source points (N, 3) moved by the estimate and by the ground truth."""
    src_points = np.asarray(src_points, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum((apply(est, src_points) - apply(gt, src_points)) ** 2, axis=1))))


def registration_recall(successes: np.ndarray) -> float:
    """Share of successful pairs, (P,) bool -> float in [0, 1]; nan for no pairs."""
    successes = np.asarray(successes, dtype=bool)
    return float(successes.mean()) if successes.size else float("nan")


def inlier_ratio(
    src_corr_points: np.ndarray, tgt_corr_points: np.ndarray, gt: np.ndarray, radius: float = 0.1
) -> float:
    """Share of correspondences (C, 3) <-> (C, 3) within radius under the ground truth (4, 4)."""
    if len(src_corr_points) == 0:
        return 0.0
    residuals = np.linalg.norm(apply(gt, src_corr_points) - np.asarray(tgt_corr_points), axis=1)
    return float(np.mean(residuals < radius))


def feature_match_recall(inlier_ratios: np.ndarray, min_inlier_ratio: float = 0.05) -> float:
    """Share of pairs whose inlier ratio (P,) exceeds min_inlier_ratio (3DMatch's tau_2 = 5%)."""
    inlier_ratios = np.asarray(inlier_ratios, dtype=np.float64)
    return float(np.mean(inlier_ratios > min_inlier_ratio)) if inlier_ratios.size else float("nan")


def overlap_ratio(
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    transform: np.ndarray,
    radius: float,
    tgt_tree: cKDTree | None = None,
) -> float:
    """Share of source points (N, 3) that, moved by transform (4, 4), have a target point (M, 3) within radius."""
    tree = tgt_tree if tgt_tree is not None else cKDTree(np.asarray(tgt_points, dtype=np.float64))
    distances, _ = tree.query(apply(transform, np.asarray(src_points, dtype=np.float64)), k=1,
                              distance_upper_bound=radius)
    return float(np.mean(np.isfinite(distances)))

