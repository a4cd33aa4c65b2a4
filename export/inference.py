"""Registration with the torch model: preprocessing and LGR from service/, the network in between.

Used by validation during training and by the `amr-base` evaluation method;
the ONNX runtime in service/ follows the same steps without torch.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from service.geometry import (
    Correspondences,
    LGRConfig,
    Patches,
    PreprocessConfig,
    apply,
    extract_patch_correspondences,
    local_to_global_registration,
    node_correspondences,
    prepare_cloud,
)
from service.geometry.frames import (  # noqa: F401  (re-exported for training code)
    REFERENCE_VOXEL,
    ScaledFrame,
    transform_to_data_units,
    transform_to_model_units,
)

from .nn.model import CloudTensors, RegistrationModel, matching_to_numpy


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


@torch.no_grad()
def register_with_model(
    model: RegistrationModel,
    preprocess: PreprocessConfig,
    lgr: LGRConfig,
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    voxel_size: float = REFERENCE_VOXEL,
    gt_transform: np.ndarray | None = None,
    positive_radius: float = 0.05,
) -> tuple[np.ndarray, dict]:
    """Registers source (N, 3) onto target (M, 3), both in data units; returns (4, 4) and info.

    With gt_transform (4, 4, data units) the info also holds the ground-truth matching ratios
    (`ground_truth_match_ratios`, positive_radius in model units) for validation.
    """
    model.eval()
    timings = {}
    start = time.perf_counter()
    scale = REFERENCE_VOXEL / voxel_size
    src_frame = ScaledFrame(np.asarray(src_points, dtype=np.float64).mean(axis=0), scale)
    tgt_frame = ScaledFrame(np.asarray(tgt_points, dtype=np.float64).mean(axis=0), scale)
    src = prepare_cloud(src_frame.to_model(src_points), preprocess)
    tgt = prepare_cloud(tgt_frame.to_model(tgt_points), preprocess)
    timings["time_preprocess_s"] = time.perf_counter() - start
    start = time.perf_counter()
    output = model(CloudTensors.from_prepared(src), CloudTensors.from_prepared(tgt))
    timings["time_network_s"] = time.perf_counter() - start
    start = time.perf_counter()
    arrays = matching_to_numpy(output.matching)
    correspondences = extract_patch_correspondences(
        arrays["score_matrices"], arrays["src_patch_points"], arrays["tgt_patch_points"],
        arrays["src_patch_masks"], arrays["tgt_patch_masks"], lgr,
    )
    result = local_to_global_registration(correspondences, lgr)
    timings["time_lgr_s"] = time.perf_counter() - start
    info = {
        "num_superpoints": [len(src.points_c), len(tgt.points_c)],
        "num_fine_points": [len(src.points_f), len(tgt.points_f)],
        "num_node_correspondences": int(len(output.matching.src_node_corr)),
        "num_correspondences": len(correspondences),
        **timings,
    }
    if gt_transform is not None:
        info.update(ground_truth_match_ratios(
            src.points_f, tgt.points_f, src.patches, tgt.patches, output.matching.src_node_corr.numpy(), output.matching.tgt_node_corr.numpy(),
            correspondences, transform_to_model_units(gt_transform, src_frame, tgt_frame),
            positive_radius, lgr.acceptance_radius,
        ))
    if result is None:
        info["failure"] = "no patch pair had enough fine correspondences"
        return np.eye(4), info
    info.update(num_inliers=result.num_inliers, inlier_ratio=result.inlier_ratio)
    return transform_to_data_units(result.transform, src_frame, tgt_frame), info
