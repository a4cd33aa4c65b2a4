"""Runs a registration method over a pair set and scores every pair."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from ..geometry import (
    DEFAULT_FAMILIES,
    RecallThresholds,
    apply,
    grid_subsample,
    invert,
    make_transform,
    overlap_ratio,
    random_rotation,
    random_yaw_rotation,
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
)
from ..io.pairsets import Pair, PairSet
from .methods import MethodOptions, RegistrationMethod

# 3DMatch-style overlap: share of source points with a target point within
# 1.5 voxels under the ground truth (3.75 cm at 2.5 cm, as Predator's benchmark).
OVERLAP_RADIUS_VOXELS = 1.5


@dataclass
class PairResult:
    """The outcome of one pair. Distances in the pair set's units, angles in degrees, time in seconds."""

    id: str
    transform: list[list[float]] | None
    rre_deg: float
    rte: float
    rmse: float
    success: dict[str, bool]
    overlap: float | None
    time_s: float
    error: str | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        row = asdict(self)
        for key in ("rre_deg", "rte", "rmse", "time_s", "overlap"):
            value = row[key]
            if isinstance(value, float) and not math.isfinite(value):
                row[key] = None  # JSON has no NaN
        return row


def pair_overlap(pair: Pair, src_points: np.ndarray, tgt_points: np.ndarray, voxel_size: float) -> float:
    """The stored overlap of the pair, else measured on the voxelised clouds under the ground truth."""
    if pair.overlap is not None:
        return float(pair.overlap)
    src = grid_subsample(src_points, voxel_size)
    tgt = grid_subsample(tgt_points, voxel_size)
    return overlap_ratio(src, tgt, pair.T_target_source, OVERLAP_RADIUS_VOXELS * voxel_size)


def rotate_source(
    src_points: np.ndarray, gt: np.ndarray, rotation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotates the source (N, 3) by rotation (3, 3) about its centroid and returns it with the matching ground truth."""
    centroid = src_points.mean(axis=0)
    move = make_transform(rotation, centroid - rotation @ centroid)
    return apply(move, src_points), gt @ invert(move)


def evaluate_pair(
    pair: Pair,
    method: RegistrationMethod,
    options: MethodOptions,
    families: Iterable[RecallThresholds],
    source_rotation: np.ndarray | None = None,
) -> PairResult:
    """Loads one pair, registers it and scores it; a method error becomes a failed row, not an exception.

    source_rotation (3, 3), when given, is applied to the source about its
    centroid first (and folded into the ground truth), to test pairs whose
    scans start nearly aligned.
    """
    src_points, tgt_points = pair.load_source(), pair.load_target()
    gt = pair.T_target_source
    overlap = pair_overlap(pair, src_points, tgt_points, options.sampling_voxel)
    if source_rotation is not None:
        src_points, gt = rotate_source(src_points, gt, source_rotation)
    start = time.perf_counter()
    try:
        result = method(src_points, tgt_points)
    except Exception as exc:  # noqa: BLE001 - one failing pair must not stop the evaluation
        elapsed = time.perf_counter() - start
        failed = {family.name: False for family in families}
        return PairResult(pair.id, None, math.nan, math.nan, math.nan, failed, overlap, elapsed,
                          error=f"{type(exc).__name__}: {exc}")
    elapsed = time.perf_counter() - start
    est = np.asarray(result.transform, dtype=np.float64)
    rre, rte, rmse, success = score_estimate(est, gt, grid_subsample(src_points, options.sampling_voxel), families)
    return PairResult(pair.id, est.tolist(), rre, rte, rmse, success, overlap, elapsed, info=result.info)


def score_estimate(
    est: np.ndarray, gt: np.ndarray, src_sampled: np.ndarray, families: Iterable[RecallThresholds]
) -> tuple[float, float, float, dict[str, bool]]:
    """(RRE degrees, RTE, RMSE, success per family) of an estimate (4, 4) against the ground truth
    (4, 4); the RMSE is over src_sampled (N, 3), the source at the evaluation voxel."""
    rre = relative_rotation_error(est, gt)
    rte = relative_translation_error(est, gt)
    rmse = registration_rmse(src_sampled, est, gt)
    return rre, rte, rmse, {family.name: family.success(rmse, rre, rte) for family in families}


def evaluate_pair_set(
    pair_set: PairSet,
    method: RegistrationMethod,
    options: MethodOptions,
    families: Iterable[RecallThresholds] = DEFAULT_FAMILIES,
    limit: int | None = None,
    on_result: Callable[[PairResult], None] | None = None,
    random_rotation_deg: float | None = None,
    part: tuple[int, int] | None = None,
    rotation_axis: str = "any",
    repeats: int = 1,
) -> list[PairResult]:
    """Evaluates the first `limit` pairs (all by default), calling on_result after each.

    random_rotation_deg: rotate each source by a random rotation of up to this
    angle, drawn from options.seed and the pair's position, so runs repeat;
    rotation_axis "up": a yaw about z of up to that angle instead (scans of a
    levelled sensor, such as LiDAR sweeps).
    repeats: evaluate each pair this many times, each from its own rotation
    (rows `<id>#<r>`): many starts of a few pairs.
    part: (k, n) evaluates every n-th of those pairs from the k-th; the rotations
    stay those of the whole run.
    """
    if rotation_axis not in ("any", "up"):
        raise ValueError(f'rotation_axis must be "any" or "up", got {rotation_axis!r}')
    families = tuple(families)
    rows = []
    for index, pair in enumerate(pair_set.pairs[:limit]):
        if part is not None and index % part[1] != part[0]:
            continue
        for repeat in range(repeats):
            rotation = None
            if random_rotation_deg:
                # one repeat keeps the seeds of before, so earlier runs stay comparable
                rng = np.random.default_rng([options.seed, index] + ([repeat] if repeats > 1 else []))
                rotation = (random_yaw_rotation(rng, random_rotation_deg) if rotation_axis == "up"
                            else random_rotation(rng, random_rotation_deg))
            row = evaluate_pair(pair, method, options, families, rotation)
            if repeats > 1:
                row = replace(row, id=f"{row.id}#{repeat}")
            rows.append(row)
            if on_result is not None:
                on_result(row)
    return rows
