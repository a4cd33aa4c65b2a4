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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amr.errors import BundleError
from amr.geometry.metrics import relative_rotation_error
from amr.geometry.normals import pca_normals_and_variation

from .chain import ChainResult, EncodedCloud, StepResult

CALIBRATION_FORMAT = 1
# What every candidate is verified by (the search's verdict and screen read these) ...
CHECK_FEATURES = ("log_inliers", "inlier_ratio", "overlap_src", "overlap_tgt", "residual", "normal_agreement",
                  "feature_agreement")
# ... and, when both clouds have a viewpoint, the free-space checks: the share of each moved cloud
# that lies in space the other's sensor saw through (free_space_*), and the share that falls
# where that sensor saw a surface at all (seen_*: a flip that lands outside the other's view
# violates nothing, so "no violation" means little without it)
FREE_SPACE_FEATURES = ("free_space_src", "free_space_tgt", "seen_src", "seen_tgt")
FEATURE_NAMES = CHECK_FEATURES + FREE_SPACE_FEATURES
# What the hypothesis search itself says of the result it returns (search_evidence): whether the
# first chain was accepted at once, how many chains were refined, the best verdict score of a
# refined rival and the best screening score of a screened prior that lie far from the result,
# how many screened priors agree with it, and how far the returned chain's steps turned its
# prior. A symmetric flip that passes every check of its own geometry often has a strong rival
# or few agreeing priors (docs/RESULTS.md, "Issue 16: the search's own evidence").
SEARCH_FEATURES = ("first_accepted", "chains_refined", "rival_score", "rival_screen_score", "agreeing_priors",
                   "chain_turn_deg")
# What the common view's structure says of the returned result (structure_checks): a symmetric
# turn of a room lays wall on wall and floor on floor, but leaves furniture on nothing and the
# alignment free to slide or turn, which figures of the whole overlap do not show. Of the points
# off a plane (surface variation above STRUCTURE_VARIATION), the share that meet such a point of
# the other cloud (structure_overlap), and their share of the overlap (structure_share); how
# firmly the overlap's normals pin the translation and its lever arms the rotation (the smallest
# eigenvalue of each point-to-plane information matrix: translation_constraint,
# rotation_constraint); and whether the common view matches itself under a quarter, half or
# three-quarter turn about one of the principal directions of its normals (the floor's, the
# walls'), through its off-plane part's centroid (a square or round table on a floor does: such a
# view cannot tell the turn from the truth): the largest share of the overlap (symmetric_overlap)
# and of its off-plane points (symmetric_structure) that still meet the other cloud under such a
# turn. docs/RESULTS.md, "Issue 16: the common view's structure, session 21".
STRUCTURE_FEATURES = ("structure_overlap", "structure_share", "translation_constraint", "rotation_constraint",
                      "symmetric_overlap", "symmetric_structure")
STRUCTURE_VARIATION = 0.04
SYMMETRY_TURNS_DEG = (90.0, 180.0, 270.0)
# the turns go through the centroid of the overlap's off-plane points when there are this many
SYMMETRY_MIN_STRUCTURE = 20
# A candidate is a rival of the result when it is turned more than SEARCH_FAR_DEG from it or moves
# the source's centroid more than SEARCH_FAR_VOXELS voxels (0.3 m at the reference 2.5 cm) away
SEARCH_FAR_DEG = 10.0
SEARCH_FAR_VOXELS = 12.0
NORMAL_NEIGHBOURS = 10
# Free space: each cloud's range image is taken from its data frame's origin, in bins of
# FREE_SPACE_BIN_DEG of azimuth and elevation; a point of the other cloud, moved by the candidate,
# violates it when it lies more than FREE_SPACE_MARGIN (model units: 4 reference voxels) in front
# of the nearest surface seen in its bin.
FREE_SPACE_BIN_DEG = 1.0
FREE_SPACE_MARGIN = 0.1
# The origin is taken for the sensor's position only when it lies within this many RMS radii of
# the cloud's centroid (a scan in its sensor's frame; georeferenced data are not) and the cloud
# looks like what a sensor there sees: at most this share of its points hidden more than
# FREE_SPACE_MARGIN behind another of its points (40 synthetic validation fragments: 0.059 at most
# from their true origin; turned about their centroid as `amr eval --random-rotation` does, 0.16
# in the median). Otherwise the free-space features are left out.
VIEWPOINT_MAX_RADII = 5.0
VIEWPOINT_MAX_HIDDEN = 0.07


class CalibrationError(BundleError):
    """A calibration file that cannot be used."""


def _nearest_neighbours(cloud: EncodedCloud, count: int) -> np.ndarray:
    """(N, count) the `count` nearest fine points of each fine point (itself first), nearest first.
    The pyramid's radius table of the fine stage already holds them, in the same order from the
    same search, for every point with at least `count` points within the stage's radius (98-99%
    of a scan's): only the others are searched again."""
    points = cloud.points_f
    table = None
    if cloud.pyramid is not None:
        table = next((t for p, t in zip(cloud.pyramid.points, cloud.pyramid.neighbors, strict=True)
                      if p is points), None)
    if table is None or table.shape[1] < count:
        _, neighbours = cloud.tree.query(points, k=count)
        return np.asarray(neighbours).reshape(len(points), count)
    neighbours = np.array(table[:, :count])
    short = np.flatnonzero(neighbours[:, -1] >= len(points))  # a shadow entry: fewer within the radius
    if len(short):
        _, searched = cloud.tree.query(points[short], k=count)
        neighbours[short] = np.asarray(searched).reshape(len(short), count)
    return neighbours


def _local_shape(cloud: EncodedCloud) -> tuple[np.ndarray, np.ndarray]:
    key = ("normals",)
    if key not in cloud.cache:
        points = cloud.points_f
        cloud.cache[key] = pca_normals_and_variation(
            points, _nearest_neighbours(cloud, min(NORMAL_NEIGHBOURS, len(points))))
    return cloud.cache[key]


def cloud_normals(cloud: EncodedCloud) -> np.ndarray:
    """(N, 3) unit normals of the fine points (smallest principal axis of each point's
    NORMAL_NEIGHBOURS nearest points), unoriented; kept in the cloud's cache."""
    return _local_shape(cloud)[0]


def surface_variation(cloud: EncodedCloud) -> np.ndarray:
    """(N,) surface variation of the fine points' neighbourhoods (those of cloud_normals): 0 on a
    plane, up to 1/3; kept in the cloud's cache."""
    return _local_shape(cloud)[1]


def unit_features(cloud: EncodedCloud) -> np.ndarray:
    """(N, C_f) the fine-point backbone features scaled to unit length; kept in the cloud's cache."""
    key = ("unit_features",)
    if key not in cloud.cache:
        feats = np.asarray(cloud.feats_f, dtype=np.float32)
        cloud.cache[key] = feats / np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-9)
    return cloud.cache[key]


def prepare_cloud_checks(cloud: EncodedCloud, free_space: bool) -> None:
    """Computes into the cloud's cache what verifying any candidate reads of this cloud alone: its
    normals, unit descriptors and (free_space) sensor view. The runtime calls it as the cloud is
    encoded, so that with two threads it runs in that cloud's thread, beside the other's."""
    cloud_normals(cloud)
    unit_features(cloud)
    if free_space:
        _encoded_view(cloud)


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
                     radius: float, workers: int = 1) -> dict[str, float]:
    """Under transform_model (4, 4, model units): the overlap in both directions, the mean neighbour
    distance (in radii), the normal agreement (mean |cos| between neighbours' normals) and the
    feature agreement (mean cosine between neighbours' backbone descriptors: right alignments pair
    points the network describes alike, a symmetric wrong one pairs look-alike surfaces less so).
    workers > 1: the two directions at once (the searches and products release the GIL); the
    figures do not depend on it."""
    rotation, translation = transform_model[:3, :3], transform_model[:3, 3]
    for cloud in (src, tgt):  # made before the directions share them
        prepare_cloud_checks(cloud, free_space=False)

    def forward_check():
        moved_src = src.points_f @ rotation.T + translation
        return _one_way(moved_src, cloud_normals(src) @ rotation.T, src, tgt, radius)

    def backward_check():
        moved_tgt = (tgt.points_f - translation) @ rotation
        return _one_way(moved_tgt, cloud_normals(tgt) @ rotation, tgt, src, radius)

    if workers > 1:
        with ThreadPoolExecutor(2) as pool:
            later = pool.submit(backward_check)
            forward, backward = forward_check(), later.result()
    else:
        forward, backward = forward_check(), backward_check()
    return {"overlap_src": forward[0], "overlap_tgt": backward[0], "residual": 0.5 * (forward[1] + backward[1]),
            "normal_agreement": 0.5 * (forward[2] + backward[2]),
            "feature_agreement": 0.5 * (forward[3] + backward[3])}


def _structure_one_way(moved: np.ndarray, moved_normals: np.ndarray, cloud: EncodedCloud, other: EncodedCloud,
                       nearest: tuple[np.ndarray, np.ndarray]) -> tuple[float, float, float, float]:
    """The first four STRUCTURE_FEATURES one way; nearest: (distances, indices) of the moved points'
    neighbours in the other cloud within the radius (inf beyond it)."""
    distances, indices = nearest
    found = np.isfinite(distances)
    structured = surface_variation(cloud) > STRUCTURE_VARIATION
    meets = np.zeros(len(moved), dtype=bool)
    meets[found] = surface_variation(other)[indices[found]] > STRUCTURE_VARIATION
    structure_overlap = float((meets & structured).sum() / max(int(structured.sum()), 1))
    if found.sum() < 3:
        return structure_overlap, float(structured[found].mean()) if found.any() else 0.0, 0.0, 0.0
    overlap_points, overlap_normals = moved[found].astype(np.float64), moved_normals[found].astype(np.float64)
    translation = np.linalg.eigvalsh(overlap_normals.T @ overlap_normals / len(overlap_normals))[0]
    # lever arms about the overlap's centroid in units of its RMS radius, so the figure has no unit
    arms = overlap_points - overlap_points.mean(axis=0)
    arms /= max(float(np.sqrt((arms ** 2).sum(axis=1).mean())), 1e-12)
    levers = np.cross(arms, overlap_normals)
    rotation = np.linalg.eigvalsh(levers.T @ levers / len(levers))[0]
    return structure_overlap, float(structured[found].mean()), float(translation), float(rotation)


def _self_symmetry(moved: np.ndarray, moved_normals: np.ndarray, cloud: EncodedCloud, other: EncodedCloud,
                   found: np.ndarray, radius: float) -> tuple[float, float]:
    """(symmetric_overlap, symmetric_structure) of one cloud's points (N, 3) and normals moved into
    the other's frame, found (N,) those with a neighbour there within radius. The turns' axes are
    the eigenvectors of the overlap's normal scatter, which man-made scenes align with their floor
    and walls (the points' own principal axes wander on anything near isotropic, such as a cube)."""
    from scipy.spatial.transform import Rotation

    overlap, normals = moved[found].astype(np.float64), moved_normals[found].astype(np.float64)
    structured = (surface_variation(cloud) > STRUCTURE_VARIATION)[found]
    if len(overlap) < 10:
        return 0.0, 0.0
    centre = (overlap[structured] if structured.sum() >= SYMMETRY_MIN_STRUCTURE else overlap).mean(axis=0)
    _, axes = np.linalg.eigh(normals.T @ normals)
    best_all = best_structure = 0.0
    for axis in axes.T:
        for angle in SYMMETRY_TURNS_DEG:
            turn = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
            met = np.isfinite(other.tree.query((overlap - centre) @ turn.T + centre, distance_upper_bound=radius)[0])
            best_all = max(best_all, float(met.mean()))
            if structured.any():
                best_structure = max(best_structure, float(met[structured].mean()))
    return best_all, best_structure


def structure_checks(src: EncodedCloud, tgt: EncodedCloud, transform_model: np.ndarray,
                     radius: float) -> dict[str, float]:
    """STRUCTURE_FEATURES under transform_model (4, 4, model units): the first four the mean of
    both directions, the symmetry of the source's overlap moved onto the target; the overlap is
    what finds the other cloud within radius (model units)."""
    rotation, translation = transform_model[:3, :3], transform_model[:3, 3]
    moved_src, moved_normals = src.points_f @ rotation.T + translation, cloud_normals(src) @ rotation.T
    moved_tgt = (tgt.points_f - translation) @ rotation
    # the forward neighbours serve both the forward figures and the symmetry's overlap
    nearest_src = tgt.tree.query(moved_src, distance_upper_bound=radius)
    forward = _structure_one_way(moved_src, moved_normals, src, tgt, nearest_src)
    backward = _structure_one_way(moved_tgt, cloud_normals(tgt) @ rotation, tgt, src,
                                  src.tree.query(moved_tgt, distance_upper_bound=radius))
    figures = [0.5 * (a + b) for a, b in zip(forward, backward, strict=True)]
    symmetry = _self_symmetry(moved_src, moved_normals, src, tgt, np.isfinite(nearest_src[0]), radius)
    return dict(zip(STRUCTURE_FEATURES, [*figures, *symmetry], strict=True))


def _sensor_view(points_model: np.ndarray, origin_model: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(viewpoint (3,), its range image) when the data frame's origin (origin_model) passes for
    the cloud's sensor: within VIEWPOINT_MAX_RADII RMS radii of its centroid, hiding at most
    VIEWPOINT_MAX_HIDDEN of its points behind others; else None (see the constants)."""
    centroid = points_model.mean(axis=0)
    radius = math.sqrt(float(np.mean(np.sum((points_model - centroid) ** 2, axis=1))))
    if not np.all(np.isfinite(origin_model)) or np.linalg.norm(origin_model - centroid) > VIEWPOINT_MAX_RADII * radius:
        return None
    viewpoint = np.asarray(origin_model, dtype=np.float64)
    index, ranges = _bins(points_model - viewpoint)
    depth = _nearest_per_bin(index, ranges)
    hidden = ranges > depth[index] + FREE_SPACE_MARGIN
    return (viewpoint, depth) if float(hidden.mean()) <= VIEWPOINT_MAX_HIDDEN else None


def cloud_viewpoint(points_model: np.ndarray, origin_model: np.ndarray) -> np.ndarray | None:
    """The sensor position (3,) in model units, taken to be the data frame's origin when it
    passes for the cloud's sensor (see _sensor_view); else None."""
    view = _sensor_view(points_model, origin_model)
    return None if view is None else view[0]


_COLUMNS = int(math.ceil(360.0 / FREE_SPACE_BIN_DEG))
_ROWS = int(math.ceil(180.0 / FREE_SPACE_BIN_DEG)) + 1


def _bins(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spherical bin index and range of (N, 3) offsets from a viewpoint."""
    ranges = np.linalg.norm(offsets, axis=1)
    azimuth = np.degrees(np.arctan2(offsets[:, 1], offsets[:, 0])) + 180.0
    elevation = np.degrees(np.arcsin(np.clip(offsets[:, 2] / np.maximum(ranges, 1e-12), -1.0, 1.0))) + 90.0
    row = np.minimum((elevation / FREE_SPACE_BIN_DEG).astype(np.int64), _ROWS - 1)
    column = np.minimum((azimuth / FREE_SPACE_BIN_DEG).astype(np.int64), _COLUMNS - 1)
    return row * _COLUMNS + column, ranges


def _nearest_per_bin(index: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    depth = np.full(_ROWS * _COLUMNS, np.inf)
    np.minimum.at(depth, index, ranges)
    return depth


def free_space_violation(moved_model: np.ndarray, depth: np.ndarray, viewpoint: np.ndarray) -> tuple[float, float]:
    """(violation, seen) of the moved points (N, 3, in the viewer's model frame). seen: the share
    that falls in bins where the viewer saw a surface; violation: the share of those that lie
    more than FREE_SPACE_MARGIN in front of it (the viewer's sensor looked through that space and
    found it empty, so a right alignment puts nothing there)."""
    index, ranges = _bins(moved_model - viewpoint)
    seen_depth = depth[index]
    seen = np.isfinite(seen_depth)
    count = np.count_nonzero(seen)
    if not count:
        return 0.0, 0.0
    return float(np.count_nonzero(seen & (ranges < seen_depth - FREE_SPACE_MARGIN)) / count), float(count / len(seen))


def free_space_checks(src_points: np.ndarray, src_origin: np.ndarray, tgt_points: np.ndarray,
                      tgt_origin: np.ndarray, transform_model: np.ndarray) -> dict[str, float] | None:
    """FREE_SPACE_FEATURES of a candidate transform_model (4, 4), from each cloud's fine points
    (N, 3), (M, 3) in model frames that are not turned (the bins are axis-aligned) and its data
    frame's origin (3,) in the same frame; None when either cloud has no usable viewpoint."""
    return _free_space(src_points, _sensor_view(src_points, src_origin), tgt_points,
                       _sensor_view(tgt_points, tgt_origin), transform_model)


def _free_space(src_points: np.ndarray, src_view, tgt_points: np.ndarray, tgt_view,
                transform_model: np.ndarray) -> dict[str, float] | None:
    if src_view is None or tgt_view is None:
        return None
    rotation, translation = transform_model[:3, :3], transform_model[:3, 3]
    moved_src = src_points @ rotation.T + translation
    moved_tgt = (tgt_points - translation) @ rotation
    (src_viewpoint, src_depth), (tgt_viewpoint, tgt_depth) = src_view, tgt_view
    free_src, seen_src = free_space_violation(moved_src, tgt_depth, tgt_viewpoint)
    free_tgt, seen_tgt = free_space_violation(moved_tgt, src_depth, src_viewpoint)
    return {"free_space_src": free_src, "free_space_tgt": free_tgt, "seen_src": seen_src, "seen_tgt": seen_tgt}


def _encoded_view(cloud: EncodedCloud):
    """_sensor_view of an encoded cloud's fine points from its data frame's origin, kept in the
    cloud's cache (every candidate of a search reads it); None for a turned frame, whose bins
    the calibration was not fitted on."""
    key = ("sensor_view",)
    if key not in cloud.cache:
        view = None
        if cloud.frame.rotation is None:
            view = _sensor_view(cloud.points_f, cloud.frame.to_model(np.zeros((1, 3)))[0])
        cloud.cache[key] = view
    return cloud.cache[key]


def encoded_free_space(src: EncodedCloud, tgt: EncodedCloud, transform_model: np.ndarray) -> dict[str, float] | None:
    """free_space_checks of two encoded clouds under transform_model (4, 4, between their model
    frames); None when either has no usable viewpoint or a turned frame."""
    return _free_space(src.points_f, _encoded_view(src), tgt.points_f, _encoded_view(tgt), transform_model)


def verification_features(src: EncodedCloud, tgt: EncodedCloud, transform_model: np.ndarray,
                          step: StepResult, radius: float, workers: int = 1) -> dict[str, float]:
    """CHECK_FEATURES of one candidate: its last network step's LGR figures and the geometric checks
    (`workers` threads)."""
    inliers = step.num_inliers or 0
    return {"log_inliers": math.log1p(inliers), "inlier_ratio": float(step.inlier_ratio or 0.0),
            **geometric_checks(src, tgt, transform_model, radius, workers)}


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


def _far_apart(a: np.ndarray, b: np.ndarray, centre: np.ndarray, far_distance: float) -> bool:
    """Whether transforms a, b (4, 4, data units) differ by more than SEARCH_FAR_DEG of rotation
    or move `centre` (3,) more than far_distance (data units) apart."""
    if relative_rotation_error(a, b) > SEARCH_FAR_DEG:
        return True
    return float(np.linalg.norm((a[:3, :3] - b[:3, :3]) @ centre + a[:3, 3] - b[:3, 3])) > far_distance


def search_evidence(summary: dict, centre: np.ndarray, voxel_size: float) -> dict[str, float]:
    """SEARCH_FEATURES of the result a hypothesis search returned, from its summary
    (HypothesisSearch.summary(): the candidates' transforms in data units, the returned one's
    `prior_transform` among them), the source's centroid
    `centre` (3,) and the voxel it was registered at (data units). The runtime and the fitting
    of the flag both compute them here, from the same summary."""
    candidates = summary["candidates"]
    chosen = np.asarray(candidates[summary["chosen"]]["transform"], dtype=np.float64)
    prior = np.asarray(candidates[summary["chosen"]]["prior_transform"], dtype=np.float64)
    centre = np.asarray(centre, dtype=np.float64)
    far_distance = SEARCH_FAR_VOXELS * float(voxel_size)

    def far(transform) -> bool:
        return _far_apart(np.asarray(transform, dtype=np.float64), chosen, centre, far_distance)

    rival_scores = [c["score"] for c in candidates
                    if c["refined"] and c["score"] is not None and far(c["transform"])]
    screened = [c for c in candidates if c.get("screen_transform") is not None]
    rival_screens = [c["screen_score"] for c in screened if c["screen_score"] is not None and far(c["screen_transform"])]
    return {"first_accepted": float(summary["stopped_after_first"]), "chains_refined": float(summary["refined"]),
            "rival_score": float(max(rival_scores, default=0.0)),
            "rival_screen_score": float(max(rival_screens, default=0.0)),
            "agreeing_priors": float(sum(not far(c["screen_transform"]) for c in screened)),
            "chain_turn_deg": relative_rotation_error(chosen, prior)}


KNOWN_FEATURES = FEATURE_NAMES + SEARCH_FEATURES + STRUCTURE_FEATURES


def _check_known(features: tuple[str, ...]) -> None:
    unknown = set(features) - set(KNOWN_FEATURES)
    if unknown:
        raise CalibrationError(f"unknown verification features {sorted(unknown)}; known: {KNOWN_FEATURES}")


@dataclass(frozen=True)
class LogisticModel:
    """P = sigmoid(bias + weights . (features - mean) / scale), over named features."""

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float

    def __post_init__(self) -> None:
        _check_known(self.features)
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


class TreeEnsembleModel:
    """P = a tree ensemble over named features (gradient-boosted trees, fitted by
    bench/fit_verification.py `fit-flag-boosted`), stored as an ONNX graph of the ai.onnx.ml
    TreeEnsembleClassifier beside the calibration and run by onnxruntime, one thread.

    Trees read interactions a logistic model cannot (a high inlier ratio with a large free-space
    violation): on validation they lifted `registered`'s recall at 98% precision (docs/RESULTS.md,
    "Issue 16: a boosted free-space flag"). The graph takes (R, F) float32 or float64 features in
    `features` order and returns the class probabilities (R, 2) last.
    """

    def __init__(self, features: tuple[str, ...], file: str, path: Path) -> None:
        _check_known(features)
        from .onnx_networks import make_session

        self.features, self.file = tuple(features), file
        try:
            self._session = make_session(Path(path), 1)
        except BundleError as exc:
            raise CalibrationError(f"the tree model {file}: {exc}") from exc
        inputs = self._session.get_inputs()
        if len(inputs) != 1 or inputs[0].shape[-1] not in (len(self.features), None, "None"):
            raise CalibrationError(f"the tree model {file} must take one (R, {len(self.features)}) input")
        self._input = inputs[0].name
        self._dtype = np.float64 if inputs[0].type == "tensor(double)" else np.float32

    def probabilities(self, rows: np.ndarray) -> np.ndarray:
        """(R,) P(right) of (R, F) feature rows in `features` order."""
        outputs = self._session.run(None, {self._input: np.asarray(rows, dtype=self._dtype).reshape(-1, len(self.features))})
        return np.asarray(outputs[-1], dtype=np.float64)[:, 1]

    def probability(self, features: dict[str, float]) -> float:
        return float(self.probabilities(np.array([[features[name] for name in self.features]]))[0])

    def to_dict(self) -> dict:
        return {"kind": "onnx-trees", "file": self.file, "features": list(self.features)}


FlagModel = LogisticModel | TreeEnsembleModel


def _model_from_dict(data: dict, directory: Path | None) -> FlagModel:
    """A LogisticModel, or ({"kind": "onnx-trees", "file", "features"}) a TreeEnsembleModel whose
    graph lies in `directory`."""
    if data.get("kind", "logistic") == "logistic":
        return LogisticModel.from_dict(data)
    if data["kind"] != "onnx-trees":
        raise CalibrationError(f"unknown model kind {data['kind']!r}; known: logistic, onnx-trees")
    if directory is None:
        raise CalibrationError("a tree model needs the calibration's folder (Calibration.load)")
    name = str(data["file"])
    if Path(name).name != name:
        raise CalibrationError(f"a tree model's file must lie beside the calibration, got {name!r}")
    path = Path(directory) / name
    if not path.is_file():
        raise CalibrationError(f"the tree model {name} is missing from {directory}")
    return TreeEnsembleModel(tuple(data["features"]), name, path)


@dataclass(frozen=True)
class Flag:
    """One model behind `registered`: P(right) of a returned result over its features, called
    registered at or above threshold (chosen on validation for the precision in provenance)."""

    model: FlagModel
    threshold: float

    def applies(self, features: dict[str, float]) -> bool:
        return all(name in features for name in self.model.features)

    def to_dict(self) -> dict:
        return {"model": self.model.to_dict(), "threshold": self.threshold}

    @classmethod
    def from_dict(cls, data: dict, directory: Path | None) -> Flag:
        return cls(_model_from_dict(data["model"], directory), float(data["threshold"]))


@dataclass(frozen=True)
class Calibration:
    """verdict: P(right) of a refined candidate, which picks among candidates and ends the search;
    verdict_free_space: the same with the free-space checks among its features, used instead for
    candidates whose clouds both have a viewpoint (so is screen_free_space for screen); screen: P(a screened prior refines to a right answer), which orders the rotations to refine
    (None: by the base head's inliers); flag: P(right) of the result the search returns, the
    `confidence` callers see (fitted on returned results only, so it is calibrated for them; None:
    the verdict's); flag_free_space: the same with the free-space checks among its features, used
    when both clouds have a viewpoint, against registered_threshold_free_space; flags: tried
    before those two, in order, the first whose features a result has answers (the search's
    evidence, SEARCH_FEATURES, is there only when the search ran with the calibrated defaults).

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
    verdict_free_space: LogisticModel | None = None
    screen_free_space: LogisticModel | None = None
    flag: LogisticModel | None = None
    flag_free_space: FlagModel | None = None
    registered_threshold_free_space: float = 1.0
    scale_range: ScaleRange | None = None
    search: dict[str, int] = field(default_factory=dict)
    flags: tuple[Flag, ...] = ()
    provenance: dict[str, Any] = field(default_factory=dict)
    format: int = CALIBRATION_FORMAT

    @property
    def files(self) -> tuple[str, ...]:
        """The files beside calibration.json that it reads (a bundle must checksum them too)."""
        models = (self.flag_free_space, *(f.model for f in self.flags))
        return tuple(m.file for m in models if isinstance(m, TreeEnsembleModel))

    @property
    def uses_free_space(self) -> bool:
        """Whether a search should compute the free-space checks of its candidates."""
        return (any(m is not None for m in (self.verdict_free_space, self.screen_free_space, self.flag_free_space))
                or any(set(FREE_SPACE_FEATURES) <= set(f.model.features) for f in self.flags))

    @property
    def uses_search_evidence(self) -> bool:
        """Whether a flag reads SEARCH_FEATURES (the runtime then computes them, for default searches)."""
        return any(set(SEARCH_FEATURES) & set(f.model.features) for f in self.flags)

    @property
    def uses_structure(self) -> bool:
        """Whether a flag reads STRUCTURE_FEATURES (the runtime then computes them for the result)."""
        return any(set(STRUCTURE_FEATURES) & set(f.model.features) for f in self.flags)

    def candidate_score(self, features: dict[str, float]) -> float:
        if self.verdict_free_space is not None and all(name in features for name in FREE_SPACE_FEATURES):
            return self.verdict_free_space.probability(features)
        return self.verdict.probability(features)

    def screen_score(self, features: dict[str, float]) -> float | None:
        """P(a screened prior refines to a right answer), by screen_free_space where the features
        have the free-space checks; None without a screening model."""
        if self.screen_free_space is not None and all(name in features for name in FREE_SPACE_FEATURES):
            return self.screen_free_space.probability(features)
        return None if self.screen is None else self.screen.probability(features)

    def flag_for(self, features: dict[str, float]) -> Flag:
        """The flag that judges a returned result with these features: the first of `flags` whose
        features it has, else the free-space flag where it has the free-space checks, else the
        plain flag (or the verdict)."""
        for flag in self.flags:
            if flag.applies(features):
                return flag
        if self.flag_free_space is not None and all(name in features for name in FREE_SPACE_FEATURES):
            return Flag(self.flag_free_space, self.registered_threshold_free_space)
        return Flag(self.flag or self.verdict, self.registered_threshold)

    def confidence(self, features: dict[str, float]) -> float:
        """The calibrated probability that a returned result is right (by `flag_for`)."""
        return self.flag_for(features).model.probability(features)

    def registered(self, features: dict[str, float]) -> tuple[float, bool]:
        """(confidence, registered) of a returned result, by the flag that judges it against its
        own threshold."""
        flag = self.flag_for(features)
        confidence = flag.model.probability(features)
        return confidence, bool(confidence >= flag.threshold)

    def to_dict(self) -> dict:
        return {"format": self.format, "verdict": self.verdict.to_dict(),
                "screen": None if self.screen is None else self.screen.to_dict(),
                "verdict_free_space": None if self.verdict_free_space is None else self.verdict_free_space.to_dict(),
                "screen_free_space": None if self.screen_free_space is None else self.screen_free_space.to_dict(),
                "flag": None if self.flag is None else self.flag.to_dict(),
                "flag_free_space": None if self.flag_free_space is None else self.flag_free_space.to_dict(),
                "registered_threshold_free_space": self.registered_threshold_free_space,
                "registered_threshold": self.registered_threshold, "accept_threshold": self.accept_threshold,
                "scale_range": None if self.scale_range is None else asdict(self.scale_range),
                "search": dict(self.search), "flags": [f.to_dict() for f in self.flags],
                "provenance": self.provenance}

    @classmethod
    def from_dict(cls, data: dict, directory: Path | None = None) -> Calibration:
        """directory: where the files of tree models lie (None: a calibration of logistic models only)."""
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
                verdict_free_space=(LogisticModel.from_dict(data["verdict_free_space"])
                                    if data.get("verdict_free_space") else None),
                screen_free_space=(LogisticModel.from_dict(data["screen_free_space"])
                                   if data.get("screen_free_space") else None),
                flag=LogisticModel.from_dict(data["flag"]) if data.get("flag") else None,
                flag_free_space=(_model_from_dict(data["flag_free_space"], directory)
                                 if data.get("flag_free_space") else None),
                registered_threshold_free_space=float(data.get("registered_threshold_free_space", 1.0)),
                scale_range=ScaleRange(**scale_range) if scale_range else None,
                search={k: int(v) for k, v in data.get("search", {}).items()},
                flags=tuple(Flag.from_dict(f, directory) for f in data.get("flags", ())),
                provenance=dict(data.get("provenance", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationError):
                raise
            raise CalibrationError(f"the calibration is malformed ({type(exc).__name__}: {exc})") from exc

    @classmethod
    def load(cls, path: Path) -> Calibration:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()), Path(path).parent)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path} is not valid JSON: {exc}") from exc
