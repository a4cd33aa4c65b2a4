"""Verification of a registration from geometry, and the calibrated model that turns it into a
confidence and a `registered` flag.

The network's own score (its LGR inlier count) ranks hypotheses well but cannot say how far
to trust the winner: a wrong answer on a symmetric room can have many inliers. So each
candidate is also checked in numpy against the clouds themselves, under its transform: how much
of each cloud finds the other within the anchor radius, in both directions, how close those
neighbours are, and whether their surface normals agree. A small logistic model over these
figures, fitted on synthetic validation pairs (`bench/fit_verification.py`, never on test
pairs), gives P(registered); the bundle ships it as `calibration.json`, checksummed like the
graphs.

Units: model units throughout (the clouds' model frames), so the figures do not depend on the
caller's units.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .chain import ChainResult, EncodedCloud, StepResult

CALIBRATION_FORMAT = 1
FEATURE_NAMES = ("log_inliers", "inlier_ratio", "overlap_src", "overlap_tgt", "residual", "normal_agreement")
NORMAL_NEIGHBOURS = 10


class CalibrationError(ValueError):
    """A calibration file that cannot be used."""


def cloud_normals(cloud: EncodedCloud) -> np.ndarray:
    """(N, 3) unit normals of the fine points (smallest principal axis of each point's
    NORMAL_NEIGHBOURS nearest points), unoriented; kept in the cloud's cache."""
    key = ("normals",)
    if key not in cloud.cache:
        points = cloud.points_f
        count = min(NORMAL_NEIGHBOURS, len(points))
        _, neighbours = cloud.tree.query(points, k=count)
        neighbours = np.asarray(neighbours).reshape(len(points), count)
        local = points[neighbours] - points[neighbours].mean(axis=1, keepdims=True)
        covariances = np.einsum("nki,nkj->nij", local, local)
        _, vectors = np.linalg.eigh(covariances)
        cloud.cache[key] = vectors[:, :, 0]
    return cloud.cache[key]


def _one_way(moved: np.ndarray, moved_normals: np.ndarray, other: EncodedCloud, radius: float):
    distances, indices = other.tree.query(moved, distance_upper_bound=radius)
    found = np.isfinite(distances)
    if not np.any(found):
        return 0.0, 1.0, 0.0
    agreement = np.abs(np.einsum("ni,ni->n", moved_normals[found], cloud_normals(other)[indices[found]]))
    return float(found.mean()), float(distances[found].mean() / radius), float(agreement.mean())


def geometric_checks(src: EncodedCloud, tgt: EncodedCloud, transform_model: np.ndarray,
                     radius: float) -> dict[str, float]:
    """Overlap in both directions, mean neighbour distance (in radii) and normal agreement
    (mean |cos| between matched points' normals) under transform_model (4, 4, model units)."""
    rotation, translation = transform_model[:3, :3], transform_model[:3, 3]
    moved_src = src.points_f @ rotation.T + translation
    overlap_src, residual_src, normals_src = _one_way(moved_src, cloud_normals(src) @ rotation.T, tgt, radius)
    moved_tgt = (tgt.points_f - translation) @ rotation
    overlap_tgt, residual_tgt, normals_tgt = _one_way(moved_tgt, cloud_normals(tgt) @ rotation, src, radius)
    return {"overlap_src": overlap_src, "overlap_tgt": overlap_tgt,
            "residual": 0.5 * (residual_src + residual_tgt), "normal_agreement": 0.5 * (normals_src + normals_tgt)}


def verification_features(src: EncodedCloud, tgt: EncodedCloud, transform_model: np.ndarray,
                          step: StepResult, radius: float) -> dict[str, float]:
    """FEATURE_NAMES of one candidate: its last network step's LGR figures and the geometric checks."""
    inliers = step.num_inliers or 0
    return {"log_inliers": math.log1p(inliers), "inlier_ratio": float(step.inlier_ratio or 0.0),
            **geometric_checks(src, tgt, transform_model, radius)}


def last_network_step(chain: ChainResult) -> StepResult:
    """The last step that a network ran (a caller's prior with no steps has none: an empty step)."""
    for step in reversed(chain.steps):
        if step.model is not None:
            return step
    return chain.steps[-1]


@dataclass(frozen=True)
class ScaleRange:
    """Superpoints per cloud that the model was trained on (synthetic fragments at the reference
    voxel): low/high bound the range automatic scale aims for, median is its target."""

    low: float
    median: float
    high: float


@dataclass(frozen=True)
class Calibration:
    """P(registered) = sigmoid(bias + weights . (features - mean) / scale).

    registered_threshold: the confidence at or above which a result is called registered
    (chosen on validation pairs for the precision it states in provenance); accept_threshold:
    the confidence at which a hypothesis is kept without trying others; search: the measured
    defaults of the hypothesis search ("hypotheses", "refine_top"); scale_range: what automatic
    scale aims for.
    """

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    registered_threshold: float
    accept_threshold: float
    scale_range: ScaleRange | None = None
    search: dict[str, int] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    format: int = CALIBRATION_FORMAT

    def __post_init__(self) -> None:
        unknown = set(self.features) - set(FEATURE_NAMES)
        if unknown:
            raise CalibrationError(f"unknown verification features {sorted(unknown)}; known: {FEATURE_NAMES}")
        sizes = {len(self.features), len(self.mean), len(self.scale), len(self.weights)}
        if len(sizes) != 1:
            raise CalibrationError("features, mean, scale and weights must have one length")
        if not all(math.isfinite(v) for v in (*self.mean, *self.scale, *self.weights, self.bias)):
            raise CalibrationError("calibration parameters must be finite")
        if any(v <= 0 for v in self.scale):
            raise CalibrationError("calibration scales must be positive")

    def confidence(self, features: dict[str, float]) -> float:
        z = self.bias + sum(w * (features[name] - m) / s for name, m, s, w in
                            zip(self.features, self.mean, self.scale, self.weights, strict=True))
        return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))

    def to_dict(self) -> dict:
        data = asdict(self)
        data["features"] = list(self.features)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> Calibration:
        if data.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"calibration format {data.get('format')!r}; this runtime reads "
                                   f"{CALIBRATION_FORMAT}")
        try:
            scale_range = data.get("scale_range")
            return cls(
                features=tuple(data["features"]), mean=tuple(map(float, data["mean"])),
                scale=tuple(map(float, data["scale"])), weights=tuple(map(float, data["weights"])),
                bias=float(data["bias"]), registered_threshold=float(data["registered_threshold"]),
                accept_threshold=float(data["accept_threshold"]),
                scale_range=ScaleRange(**scale_range) if scale_range else None,
                search={k: int(v) for k, v in data.get("search", {}).items()},
                provenance=dict(data.get("provenance", {})),
            )
        except (KeyError, TypeError) as exc:
            raise CalibrationError(f"the calibration is malformed ({type(exc).__name__}: {exc})") from exc

    @classmethod
    def load(cls, path: Path) -> Calibration:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path} is not valid JSON: {exc}") from exc
