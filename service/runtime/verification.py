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

from amr.errors import BundleError

from .chain import ChainResult, EncodedCloud, StepResult

CALIBRATION_FORMAT = 1
FEATURE_NAMES = ("log_inliers", "inlier_ratio", "overlap_src", "overlap_tgt", "residual", "normal_agreement",
                 "feature_agreement")
NORMAL_NEIGHBOURS = 10


class CalibrationError(BundleError):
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


def unit_features(cloud: EncodedCloud) -> np.ndarray:
    """(N, C_f) the fine-point backbone features scaled to unit length; kept in the cloud's cache."""
    key = ("unit_features",)
    if key not in cloud.cache:
        feats = np.asarray(cloud.feats_f, dtype=np.float32)
        cloud.cache[key] = feats / np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-9)
    return cloud.cache[key]


def _one_way(moved: np.ndarray, moved_normals: np.ndarray, cloud: EncodedCloud, other: EncodedCloud,
             radius: float):
    distances, indices = other.tree.query(moved, distance_upper_bound=radius)
    found = np.isfinite(distances)
    if not np.any(found):
        return 0.0, 1.0, 0.0, 0.0
    mine, theirs = np.nonzero(found)[0], indices[found]
    normals = np.abs(np.einsum("ni,ni->n", moved_normals[mine], cloud_normals(other)[theirs]))
    descriptors = np.einsum("ni,ni->n", unit_features(cloud)[mine], unit_features(other)[theirs])
    return (float(found.mean()), float(distances[found].mean() / radius), float(normals.mean()),
            float(descriptors.mean()))


def geometric_checks(src: EncodedCloud, tgt: EncodedCloud, transform_model: np.ndarray,
                     radius: float) -> dict[str, float]:
    """Under transform_model (4, 4, model units): the overlap in both directions, the mean neighbour
    distance (in radii), the normal agreement (mean |cos| between neighbours' normals) and the
    feature agreement (mean cosine between neighbours' backbone descriptors: right alignments pair
    points the network describes alike, a symmetric wrong one pairs look-alike surfaces less so)."""
    rotation, translation = transform_model[:3, :3], transform_model[:3, 3]
    moved_src = src.points_f @ rotation.T + translation
    forward = _one_way(moved_src, cloud_normals(src) @ rotation.T, src, tgt, radius)
    moved_tgt = (tgt.points_f - translation) @ rotation
    backward = _one_way(moved_tgt, cloud_normals(tgt) @ rotation, tgt, src, radius)
    return {"overlap_src": forward[0], "overlap_tgt": backward[0], "residual": 0.5 * (forward[1] + backward[1]),
            "normal_agreement": 0.5 * (forward[2] + backward[2]),
            "feature_agreement": 0.5 * (forward[3] + backward[3])}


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
class LogisticModel:
    """P = sigmoid(bias + weights . (features - mean) / scale), over named features."""

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float

    def __post_init__(self) -> None:
        unknown = set(self.features) - set(FEATURE_NAMES)
        if unknown:
            raise CalibrationError(f"unknown verification features {sorted(unknown)}; known: {FEATURE_NAMES}")
        if len({len(self.features), len(self.mean), len(self.scale), len(self.weights)}) != 1:
            raise CalibrationError("features, mean, scale and weights must have one length")
        if not all(math.isfinite(v) for v in (*self.mean, *self.scale, *self.weights, self.bias)):
            raise CalibrationError("calibration parameters must be finite")
        if any(v <= 0 for v in self.scale):
            raise CalibrationError("calibration scales must be positive")

    def probability(self, features: dict[str, float]) -> float:
        z = self.bias + sum(w * (features[name] - m) / s for name, m, s, w in
                            zip(self.features, self.mean, self.scale, self.weights, strict=True))
        return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))

    def to_dict(self) -> dict:
        return {"features": list(self.features), "mean": list(self.mean), "scale": list(self.scale),
                "weights": list(self.weights), "bias": self.bias}

    @classmethod
    def from_dict(cls, data: dict) -> LogisticModel:
        return cls(tuple(data["features"]), tuple(map(float, data["mean"])), tuple(map(float, data["scale"])),
                   tuple(map(float, data["weights"])), float(data["bias"]))


@dataclass(frozen=True)
class Calibration:
    """verdict: P(right) of a refined candidate, which picks among candidates and ends the search;
    screen: P(a screened prior refines to a right answer), which orders the rotations to refine
    (None: by the base head's inliers); flag: P(right) of the result the search returns, the
    `confidence` callers see (fitted on returned results only, so it is calibrated for them; None:
    the verdict's).

    registered_threshold: the confidence at or above which a result is called registered
    (chosen on validation pairs for the precision it states in provenance); accept_threshold:
    the confidence at which a hypothesis is kept without trying others; search: the measured
    defaults of the hypothesis search ("hypotheses", "refine_top"); scale_range: what automatic
    scale aims for.
    """

    verdict: LogisticModel
    registered_threshold: float
    accept_threshold: float
    screen: LogisticModel | None = None
    flag: LogisticModel | None = None
    scale_range: ScaleRange | None = None
    search: dict[str, int] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    format: int = CALIBRATION_FORMAT

    def candidate_score(self, features: dict[str, float]) -> float:
        return self.verdict.probability(features)

    def confidence(self, features: dict[str, float]) -> float:
        """The calibrated probability that a returned result is right."""
        return (self.flag or self.verdict).probability(features)

    def to_dict(self) -> dict:
        return {"format": self.format, "verdict": self.verdict.to_dict(),
                "screen": None if self.screen is None else self.screen.to_dict(),
                "flag": None if self.flag is None else self.flag.to_dict(),
                "registered_threshold": self.registered_threshold, "accept_threshold": self.accept_threshold,
                "scale_range": None if self.scale_range is None else asdict(self.scale_range),
                "search": dict(self.search), "provenance": self.provenance}

    @classmethod
    def from_dict(cls, data: dict) -> Calibration:
        if data.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"calibration format {data.get('format')!r}; this runtime reads "
                                   f"{CALIBRATION_FORMAT}")
        try:
            scale_range = data.get("scale_range")
            return cls(
                verdict=LogisticModel.from_dict(data["verdict"]),
                registered_threshold=float(data["registered_threshold"]),
                accept_threshold=float(data["accept_threshold"]),
                screen=LogisticModel.from_dict(data["screen"]) if data.get("screen") else None,
                flag=LogisticModel.from_dict(data["flag"]) if data.get("flag") else None,
                scale_range=ScaleRange(**scale_range) if scale_range else None,
                search={k: int(v) for k, v in data.get("search", {}).items()},
                provenance=dict(data.get("provenance", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationError):
                raise
            raise CalibrationError(f"the calibration is malformed ({type(exc).__name__}: {exc})") from exc

    @classmethod
    def load(cls, path: Path) -> Calibration:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path} is not valid JSON: {exc}") from exc
