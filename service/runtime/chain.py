"""The K-step AMR chain: X_0 from a prior, then X_k = f_k(X_{k-1}) with anchors, in numpy.

The networks are behind the `StepNetworks` protocol, so the same chain runs the torch
models of export/ (validation, evaluation, parity) and the ONNX graphs of a bundle
(serving): preprocessing, anchors, LGR, early stopping and the per-step report are
written once, here.

Units: the chain works in model units (each cloud centred on its centroid and scaled by
REFERENCE_VOXEL / voxel_size, see `amr.geometry.frames`); what it returns is in the
caller's units.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from amr.geometry import (
    Correspondences,
    LGRConfig,
    LGRResult,
    Patches,
    PreparedCloud,
    PreprocessConfig,
    Pyramid,
    compute_anchors,
    extract_patch_correspondences,
    local_to_global_registration,
    matched_point_mask,
    prepare_cloud,
    rotation_error_deg,
)
from amr.geometry.frames import (
    REFERENCE_VOXEL,
    ScaledFrame,
    transform_to_data_units,
    transform_to_model_units,
)
from amr.geometry.structure import StructureConfig, structure_codes


@dataclass
class EncodedCloud:
    """One cloud in model units, prepared and through the backbone (cacheable per scan).

    frame: its model frame; points_f (N, 3) fine points and points_c (M, 3) superpoints in
    model units; patches: the fine points of each superpoint; feats_c (M, C_c) superpoint
    and feats_f (N, C_f) fine-point backbone features; tree: KD-tree over points_f, reused by
    the anchors of every step; cache: room for a network implementation to keep per-cloud
    tensors across steps; pyramid: the backbone's input, kept so that the cloud can be encoded
    again in a turned frame (`rotate_encoded_cloud`) without voxelising it again; tilt_deg: its
    estimated up direction's angle from +z, for a model that levels clouds (else None).
    """

    frame: ScaledFrame
    points_f: np.ndarray
    points_c: np.ndarray
    patches: Patches
    feats_c: np.ndarray
    feats_f: np.ndarray
    tree: cKDTree
    cache: dict = field(default_factory=dict)
    pyramid: Pyramid | None = None
    tilt_deg: float | None = None


def _codes_key(config: StructureConfig) -> tuple:
    return ("structure_codes", config)


def cloud_structure_codes(cloud: EncodedCloud, config: StructureConfig, chunk_rows: int = 64) -> np.ndarray:
    """(M, M, 2 s + 1) float32 structure-embedding codes of the cloud's superpoints, computed once
    and kept in its cache: they depend on the geometry alone, so every step's head, torch or
    ONNX, reads the same array. chunk_rows bounds the temporaries (see `structure_codes`)."""
    key = _codes_key(config)
    if key not in cloud.cache:
        cloud.cache[key] = structure_codes(cloud.points_c, config, chunk_rows=chunk_rows)
    return cloud.cache[key]


def precompute_structure_codes(clouds: Sequence[EncodedCloud], config: StructureConfig, chunk_rows: int = 64,
                               workers: int = 1) -> None:
    """`cloud_structure_codes` of several clouds, in `workers` threads: numpy's ufuncs release
    the GIL, so the two clouds of a pair take the time of one when two cores are free."""
    missing = [cloud for cloud in clouds if _codes_key(config) not in cloud.cache]
    if workers > 1 and len(missing) > 1:
        with ThreadPoolExecutor(min(workers, len(missing))) as pool:
            list(pool.map(lambda cloud: cloud_structure_codes(cloud, config, chunk_rows), missing))
    for cloud in missing:
        cloud_structure_codes(cloud, config, chunk_rows)


@dataclass(frozen=True)
class PatchMatches:
    """What a step network returns for one pair: P superpoint pairs and their fine matching.

    src_node_corr, tgt_node_corr: (P,) int superpoint indices; node_corr_scores: (P,).
    score_matrices: (P, K, K) fine matching probabilities (dustbins dropped).
    src_patch_points, tgt_patch_points: (P, K, 3) model units; *_patch_masks: (P, K) bool.
    """

    src_node_corr: np.ndarray
    tgt_node_corr: np.ndarray
    node_corr_scores: np.ndarray
    score_matrices: np.ndarray
    src_patch_points: np.ndarray
    tgt_patch_points: np.ndarray
    src_patch_masks: np.ndarray
    tgt_patch_masks: np.ndarray


class StepNetworks(Protocol):
    """The learned parts. Step model 0 is the base head (reads no anchors); 1..num_step_models
    are the step heads f_k."""

    @property
    def num_step_models(self) -> int: ...

    def encode(self, prepared: PreparedCloud) -> tuple[np.ndarray, np.ndarray]:
        """Backbone of one cloud: (feats_c (M, C_c), feats_f (N, C_f)) float32."""
        ...

    def match(
        self,
        step_model: int,
        src: EncodedCloud,
        tgt: EncodedCloud,
        src_anchor_mask: np.ndarray | None,
        tgt_anchor_mask: np.ndarray | None,
    ) -> PatchMatches:
        """Head `step_model` on two encoded clouds; anchor masks (M_s,), (M_t,) bool (None for 0)."""
        ...


@dataclass(frozen=True)
class ChainConfig:
    """How the chain runs (model units where lengths are concerned).

    anchor_radius: a fine point is matched under X_{k-1} when the other cloud has a fine
        point within this distance (AMR and PEAL: 0.0375 m).
    stop_rotation_deg, stop_translation: stop early when a step moves the estimate less
        than both (translation in model units). Once registered, the chain moves by about
        0.5-1 deg per step around the answer, so a tolerance much tighter than that never
        stops it; 0.25 deg and 0.01 kept every registered pair of the session-3 chain on
        synth-lomatch and synth-match test (200 pairs each) and cut the steps run from 4.9 to
        4.2 and from 4.7 to 2.7 (docs/RESULTS.md, "Runtime: ... early stopping", session 4).
    """

    preprocess: PreprocessConfig
    lgr: LGRConfig = field(default_factory=LGRConfig)
    anchor_radius: float = 0.0375
    stop_rotation_deg: float = 0.25
    stop_translation: float = 0.01


@dataclass(frozen=True)
class StepResult:
    """One step of the chain. step: 0 for the prior, k for f_k; transform (4, 4) in data units;
    model: the step model that ran (None for a prior not made by a network).
    src_anchor_points, tgt_anchor_points: (A_s, 3), (A_t, 3) the anchor superpoints the step read,
    each in its own cloud's data frame (None at step 0); for display, not in to_dict().
    alternatives: the LGR's distinct runners-up when the chain asked for them (a base step
    screening rotations), each (transform (4, 4) data units, num_inliers, inlier_ratio); not in
    to_dict() (the hypothesis search reports the ones it verified).
    """

    step: int
    model: int | None
    transform: np.ndarray
    inlier_ratio: float | None
    num_inliers: int | None
    num_correspondences: int
    src_anchors: int | None
    tgt_anchors: int | None
    time_s: float
    moved_rotation_deg: float | None = None
    moved_translation: float | None = None
    failure: str | None = None
    src_anchor_points: np.ndarray | None = field(default=None, repr=False, compare=False)
    tgt_anchor_points: np.ndarray | None = field(default=None, repr=False, compare=False)
    alternatives: tuple[tuple[np.ndarray, int, float], ...] = field(default=(), repr=False, compare=False)

    def to_dict(self) -> dict:
        return {
            "step": self.step, "model": self.model, "transform": self.transform.tolist(),
            "inlier_ratio": self.inlier_ratio, "num_inliers": self.num_inliers,
            "num_correspondences": self.num_correspondences, "src_anchors": self.src_anchors,
            "tgt_anchors": self.tgt_anchors, "time_s": self.time_s,
            "moved_rotation_deg": self.moved_rotation_deg, "moved_translation": self.moved_translation,
            "failure": self.failure,
        }


@dataclass(frozen=True)
class ChainResult:
    """transform: final (4, 4), source into target, data units; steps: X_0..X_k as run;
    estimated_overlap: share of source fine points with a target fine point within the anchor
    radius under the final transform; stopped_early: the tolerance ended the chain."""

    transform: np.ndarray
    steps: tuple[StepResult, ...]
    estimated_overlap: float
    stopped_early: bool
    timings: dict[str, float]

    @property
    def inlier_ratio(self) -> float | None:
        return self.steps[-1].inlier_ratio


def encode_cloud(networks: StepNetworks, points: np.ndarray, preprocess: PreprocessConfig,
                 voxel_size: float = REFERENCE_VOXEL, rotation: np.ndarray | None = None) -> EncodedCloud:
    """Scales a cloud (N, 3, data units) into model units, prepares and encodes it.

    voxel_size: the data's equivalent of the model's reference voxel, in the data's units; for
    scans in metres, the model's `Manifest.reference_voxel` (0.025 indoors, 0.5 for LiDAR).
    rotation: (3, 3) a turn of the model frame (levelling); estimates still come back in the
    caller's frame.
    """
    # the networks' thread count (onnxruntime's intra-op threads) also runs the neighbour searches
    frame, prepared = _prepare(points, preprocess, voxel_size, rotation, int(getattr(networks, "threads", 1)))
    feats_c, feats_f = networks.encode(prepared)
    return EncodedCloud(frame, prepared.points_f, prepared.points_c, prepared.patches, feats_c, feats_f,
                        cKDTree(prepared.points_f), pyramid=prepared.pyramid)


def prepare_encoding(points: np.ndarray, preprocess: PreprocessConfig, voxel_size: float = REFERENCE_VOXEL,
                     rotation: np.ndarray | None = None, workers: int = 1) -> EncodedCloud:
    """What encode_cloud makes of a cloud (N, 3, data units) without the backbone: its frame, fine
    points, superpoints, patches, tree and pyramid, and no features (None). Verification figures
    that read geometry alone are computed on it as the runtime computes them."""
    frame, prepared = _prepare(points, preprocess, voxel_size, rotation, workers)
    return EncodedCloud(frame, prepared.points_f, prepared.points_c, prepared.patches, None, None,
                        cKDTree(prepared.points_f), pyramid=prepared.pyramid)


def _prepare(points: np.ndarray, preprocess: PreprocessConfig, voxel_size: float, rotation: np.ndarray | None,
             workers: int) -> tuple[ScaledFrame, PreparedCloud]:
    points = np.asarray(points, dtype=np.float64)
    frame = ScaledFrame(points.mean(axis=0), REFERENCE_VOXEL / voxel_size, rotation)
    return frame, prepare_cloud(frame.to_model(points), preprocess, workers=workers)


def rotate_encoded_cloud(networks: StepNetworks, cloud: EncodedCloud, rotation: np.ndarray,
                         fine_stage: int) -> EncodedCloud:
    """The same cloud encoded again with its model frame turned by rotation (3, 3), composed
    after any turn it already has.

    Only the backbone runs again: the voxel grid, neighbours and patches are indices, which a
    rotation leaves as they are, and the structure codes are rotation invariant, so they are
    shared. Estimates on the result are in the caller's frame like any other (see ScaledFrame).
    """
    if cloud.pyramid is None:
        raise ValueError("this encoding kept no pyramid; encode the cloud again to rotate it")
    rotation = np.asarray(rotation, dtype=np.float64)
    turn = rotation.T.astype(np.float32)
    pyramid = Pyramid(tuple(np.ascontiguousarray(p @ turn) for p in cloud.pyramid.points),
                      cloud.pyramid.neighbors, cloud.pyramid.subsampling, cloud.pyramid.upsampling)
    prepared = PreparedCloud(pyramid, cloud.patches, fine_stage)
    feats_c, feats_f = networks.encode(prepared)
    frame = ScaledFrame(cloud.frame.centre, cloud.frame.scale, rotation @ cloud.frame.rotation_matrix)
    shared = {key: value for key, value in cloud.cache.items()
              if isinstance(key, tuple) and key[0] == "structure_codes"}
    return EncodedCloud(frame, prepared.points_f, prepared.points_c, cloud.patches, feats_c, feats_f,
                        cKDTree(prepared.points_f), shared, pyramid)


def transform_change(new: np.ndarray, old: np.ndarray) -> tuple[float, float]:
    """(rotation change in degrees, translation change) between two (4, 4) transforms."""
    return (float(rotation_error_deg(new[:3, :3], old[:3, :3])),
            float(np.linalg.norm(new[:3, 3] - old[:3, 3])))


@dataclass(frozen=True)
class StepOutput:
    """One network step before the bookkeeping: the LGR result (None when no hypothesis),
    the fine correspondences and patch matches it came from, and the anchor masks used."""

    result: LGRResult | None
    correspondences: Correspondences
    matches: PatchMatches
    src_anchor_mask: np.ndarray | None
    tgt_anchor_mask: np.ndarray | None


def step_anchors(config: ChainConfig, src: EncodedCloud, tgt: EncodedCloud,
                 prior_model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Anchor masks (M_s,), (M_t,) bool under prior_model (4, 4, model units)."""
    return compute_anchors(src.points_f, tgt.points_f, src.patches, tgt.patches, prior_model,
                           config.anchor_radius, tgt_tree=tgt.tree, src_tree=src.tree)


def match_and_register(networks: StepNetworks, config: ChainConfig, step_model: int, src: EncodedCloud,
                       tgt: EncodedCloud, src_anchor_mask: np.ndarray | None,
                       tgt_anchor_mask: np.ndarray | None, alternatives: int = 0) -> StepOutput:
    """The step model's matching under the given anchor masks (None for the base), then LGR
    (keeping `alternatives` distinct runners-up)."""
    matches = networks.match(step_model, src, tgt, src_anchor_mask, tgt_anchor_mask)
    correspondences = extract_patch_correspondences(
        matches.score_matrices, matches.src_patch_points, matches.tgt_patch_points,
        matches.src_patch_masks, matches.tgt_patch_masks, config.lgr,
    )
    result = local_to_global_registration(correspondences, config.lgr, alternatives=alternatives)
    return StepOutput(result, correspondences, matches, src_anchor_mask, tgt_anchor_mask)


def register_step(networks: StepNetworks, config: ChainConfig, step_model: int, src: EncodedCloud,
                  tgt: EncodedCloud, prior_model: np.ndarray | None, alternatives: int = 0) -> StepOutput:
    """One network step: anchors from prior_model (4, 4, model units; None for the base model,
    which reads no anchors), the step model's matching, then LGR (with `alternatives` runners-up)."""
    src_anchor_mask = tgt_anchor_mask = None
    if prior_model is not None:
        src_anchor_mask, tgt_anchor_mask = step_anchors(config, src, tgt, prior_model)
    return match_and_register(networks, config, step_model, src, tgt, src_anchor_mask, tgt_anchor_mask,
                              alternatives)


def _network_step_result(step: int, step_model: int, output: StepOutput, current: np.ndarray,
                         src: EncodedCloud, tgt: EncodedCloud, started: float,
                         moved_rotation: float | None = None, moved_translation: float | None = None) -> StepResult:
    """The report of one network step; current (4, 4) is the estimate after it, model units."""
    result = output.result
    return StepResult(
        step, step_model, transform_to_data_units(current, src.frame, tgt.frame),
        result.inlier_ratio if result else None, result.num_inliers if result else None,
        len(output.correspondences),
        None if output.src_anchor_mask is None else int(output.src_anchor_mask.sum()),
        None if output.tgt_anchor_mask is None else int(output.tgt_anchor_mask.sum()),
        time.perf_counter() - started, moved_rotation,
        None if moved_translation is None else moved_translation / src.frame.scale,
        failure=None if result else "no patch pair had enough fine correspondences",
        src_anchor_points=_anchor_points(src, output.src_anchor_mask),
        tgt_anchor_points=_anchor_points(tgt, output.tgt_anchor_mask),
        alternatives=() if result is None else tuple(
            (transform_to_data_units(a.transform, src.frame, tgt.frame), a.num_inliers, a.inlier_ratio)
            for a in result.alternatives),
    )


def _anchor_points(cloud: EncodedCloud, anchor_mask: np.ndarray | None) -> np.ndarray | None:
    """The cloud's anchor superpoints (A, 3) in its data frame, float32 (None: the step read none)."""
    if anchor_mask is None:
        return None
    return cloud.frame.to_data(cloud.points_c[anchor_mask]).astype(np.float32)


def run_chain(
    networks: StepNetworks,
    config: ChainConfig,
    src: EncodedCloud,
    tgt: EncodedCloud,
    schedule: Sequence[int],
    prior: str | np.ndarray = "base",
    resume: ChainResult | None = None,
    alternatives: int = 0,
) -> ChainResult:
    """Runs X_0 = prior, then the step models of `schedule` in order, on two encoded clouds.

    schedule: step-model indices, e.g. (1, 2, 3, 4, 5) for AMR with K = 5 or (1, 1, 1) for a
        PEAL-style model applied three times; () runs the prior alone.
    prior: "base" (step model 0), "identity", or a (4, 4) transform in data units (a caller's
        guess or a classical estimate).
    resume: a chain already run on these two clouds (a prior screened alone); its steps are
        kept and the schedule runs after them, so its prior is not computed twice.
    alternatives: distinct LGR runners-up the base prior keeps (its StepResult.alternatives).
    A step whose LGR finds no hypothesis keeps the previous estimate and says so.
    """
    start = time.perf_counter()
    steps: list[StepResult] = []
    if resume is not None:
        steps.extend(resume.steps)
        current = transform_to_model_units(resume.transform, src.frame, tgt.frame)
    elif isinstance(prior, str) and prior == "base":
        output = register_step(networks, config, 0, src, tgt, None, alternatives)
        current = output.result.transform if output.result is not None else np.eye(4)
        steps.append(_network_step_result(0, 0, output, current, src, tgt, start))
    else:
        if isinstance(prior, str):
            if prior != "identity":
                raise ValueError(f"unknown prior {prior!r}: use 'base', 'identity' or a 4x4 transform")
            prior_data = np.eye(4)
        else:
            prior_data = np.asarray(prior, dtype=np.float64)
            if prior_data.shape != (4, 4):
                raise ValueError(f"a prior transform must be 4x4, got {prior_data.shape}")
        current = transform_to_model_units(prior_data, src.frame, tgt.frame)
        steps.append(StepResult(0, None, prior_data, None, None, 0, None, None, time.perf_counter() - start))

    stopped_early = False
    first = len(steps)
    # A step's output is a function of its model and its anchor masks alone (the clouds are
    # fixed), so a step whose masks were seen before in this chain replays that output instead
    # of running the head and LGR again: the same transform, bit for bit. It happens when the
    # chain cycles (X_k = X_{k-2} on a symmetric pair: every later step is then known).
    seen: dict[tuple[int, bytes, bytes], StepOutput] = {}
    for k, step_model in enumerate(schedule, start=first):
        if not 1 <= step_model <= networks.num_step_models:
            raise ValueError(f"step model {step_model} is not in 1..{networks.num_step_models}")
        step_start = time.perf_counter()
        src_anchor_mask, tgt_anchor_mask = step_anchors(config, src, tgt, current)
        key = (step_model, src_anchor_mask.tobytes(), tgt_anchor_mask.tobytes())
        output = seen.get(key)
        if output is None:
            output = seen[key] = match_and_register(networks, config, step_model, src, tgt,
                                                    src_anchor_mask, tgt_anchor_mask)
        previous = current
        if output.result is not None:
            current = output.result.transform
        moved_rotation, moved_translation = transform_change(current, previous)
        steps.append(_network_step_result(k, step_model, output, current, src, tgt, step_start,
                                          moved_rotation, moved_translation))
        if moved_rotation < config.stop_rotation_deg and moved_translation < config.stop_translation:
            stopped_early = k - first + 1 < len(schedule)
            break

    matched = matched_point_mask(src.points_f, tgt.tree, current, config.anchor_radius)
    return ChainResult(
        transform=transform_to_data_units(current, src.frame, tgt.frame),
        steps=tuple(steps),
        estimated_overlap=float(matched.mean()) if len(matched) else 0.0,
        stopped_early=stopped_early,
        timings={"chain_s": time.perf_counter() - start},
    )


def register_pair(
    networks: StepNetworks,
    config: ChainConfig,
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    schedule: Sequence[int],
    prior: str | np.ndarray = "base",
    voxel_size: float = REFERENCE_VOXEL,
) -> ChainResult:
    """Encodes both clouds (N, 3), (M, 3) in data units and runs the chain (see run_chain)."""
    start = time.perf_counter()
    src = encode_cloud(networks, src_points, config.preprocess, voxel_size)
    tgt = encode_cloud(networks, tgt_points, config.preprocess, voxel_size)
    encode_s = time.perf_counter() - start
    result = run_chain(networks, config, src, tgt, schedule, prior)
    return ChainResult(result.transform, result.steps, result.estimated_overlap, result.stopped_early,
                       {"encode_s": encode_s, **result.timings})
