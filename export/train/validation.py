"""Validation of a model during training: registration on held-out pairs through the chain that
serves, plus GeoTransformer's ground-truth matching ratios (less noisy than RR on few pairs)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from amr.geometry import (
    Correspondences,
    Patches,
    apply,
    node_correspondences,
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
)
from amr.geometry.frames import transform_to_data_units, transform_to_model_units
from amr.io.pairsets import Pair
from amr.runtime.chain import ChainConfig, EncodedCloud, StepNetworks, register_step

# RMSE below which a registration counts as a success in the training log (3DMatch's 0.2 m).
SUCCESS_RMSE = 0.2


def ground_truth_match_ratios(
    src_points_f: np.ndarray,
    tgt_points_f: np.ndarray,
    src_patches: Patches,
    tgt_patches: Patches,
    src_node_corr: np.ndarray,
    tgt_node_corr: np.ndarray,
    correspondences: Correspondences,
    gt_model: np.ndarray,
    positive_radius: float,
    acceptance_radius: float,
) -> dict[str, float]:
    """GeoTransformer's matching diagnostics, far less noisy than RR on a few pairs.

    src_points_f (N, 3), tgt_points_f (M, 3) and their patches: the fine points (model units).
    patch_inlier_ratio: share of the P predicted superpoint pairs (src_node_corr, tgt_node_corr:
    (P,) int) whose patches overlap under the ground truth gt_model (4, 4, model units);
    inlier_ratio: share of the fine correspondences within acceptance_radius (model units) of
    their partner under gt_model.
    """
    gt_nodes = node_correspondences(src_points_f, tgt_points_f, src_patches, tgt_patches, gt_model,
                                    positive_radius)
    num_tgt_nodes = len(tgt_patches.node_masks)
    gt_keys = set((gt_nodes.indices[:, 0] * num_tgt_nodes + gt_nodes.indices[:, 1]).tolist())
    pred_keys = (np.asarray(src_node_corr) * num_tgt_nodes + np.asarray(tgt_node_corr)).tolist()
    pir = float(np.mean([k in gt_keys for k in pred_keys])) if pred_keys else 0.0
    if len(correspondences):
        residuals = np.linalg.norm(apply(gt_model, correspondences.src_points) - correspondences.tgt_points, axis=1)
        ir = float(np.mean(residuals < acceptance_radius))
    else:
        ir = 0.0
    return {"gt_patch_inlier_ratio": pir, "gt_inlier_ratio": ir}


@dataclass(frozen=True)
class ValidationRow:
    """One validation pair: RMSE, RRE (deg), RTE (data units) of the estimate, the RMSE of the
    prior it started from (None for the base model), and the ground-truth matching ratios."""

    rmse: float
    rre_deg: float
    rte: float
    prior_rmse: float | None
    patch_inlier_ratio: float
    inlier_ratio: float


def validate_step(
    networks: StepNetworks,
    chain: ChainConfig,
    step_model: int,
    pair: Pair,
    src: EncodedCloud,
    tgt: EncodedCloud,
    positive_radius: float,
    prior_model: np.ndarray | None = None,
) -> ValidationRow:
    """Runs one network step (step model 0 = the base, reading no prior; else from prior_model
    (4, 4, model units)) on an encoded pair and scores it against the pair's ground truth."""
    truth_data = np.asarray(pair.T_target_source, dtype=np.float64)
    truth_model = transform_to_model_units(truth_data, src.frame, tgt.frame)
    output = register_step(networks, chain, step_model, src, tgt, prior_model)
    if output.result is not None:
        estimate_model = output.result.transform
    else:
        estimate_model = prior_model if prior_model is not None else np.eye(4)
    estimate = transform_to_data_units(estimate_model, src.frame, tgt.frame)
    live = output.matches.node_corr_scores > 0
    ratios = ground_truth_match_ratios(
        src.points_f, tgt.points_f, src.patches, tgt.patches, output.matches.src_node_corr[live],
        output.matches.tgt_node_corr[live], output.correspondences, truth_model, positive_radius,
        chain.lgr.acceptance_radius,
    )
    src_points = pair.load_source()
    prior_rmse = None
    if prior_model is not None:
        prior_rmse = registration_rmse(src_points, transform_to_data_units(prior_model, src.frame, tgt.frame),
                                       truth_data)
    return ValidationRow(registration_rmse(src_points, estimate, truth_data),
                         relative_rotation_error(estimate, truth_data), relative_translation_error(estimate, truth_data),
                         prior_rmse, ratios["gt_patch_inlier_ratio"], ratios["gt_inlier_ratio"])


def summarise_validation(rows: list[ValidationRow], seconds: float) -> dict:
    """The log record of a validation run: RR, medians over successes, mean matching ratios."""
    rmse = np.array([r.rmse for r in rows])
    ok = rmse < SUCCESS_RMSE
    rre = np.array([r.rre_deg for r in rows])
    rte = np.array([r.rte for r in rows])
    record = {
        "val_rr": float(ok.mean()),
        "val_rre_med": float(np.median(rre[ok])) if ok.any() else math.nan,
        "val_rte_med": float(np.median(rte[ok])) if ok.any() else math.nan,
        "val_pir": float(np.mean([r.patch_inlier_ratio for r in rows])),
        "val_ir": float(np.mean([r.inlier_ratio for r in rows])),
        "val_pairs": len(rows),
        "val_time_s": seconds,
    }
    if rows and rows[0].prior_rmse is not None:
        record["val_rr_prior"] = float(np.mean([r.prior_rmse < SUCCESS_RMSE for r in rows]))
    return record
