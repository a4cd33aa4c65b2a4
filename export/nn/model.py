"""The base registration network: backbone per cloud, geometric transformer per pair, coarse-to-fine matching.

The forward pass needs no ground truth. Training passes the superpoint pairs to
refine (sampled from the ground truth) instead of predicting them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from amr.geometry import Patches, PreparedCloud

from .backbone import KPConvFPN
from .config import ModelConfig
from .inputs import PyramidTensors
from .matching import LearnableLogOptimalTransport, SuperPointMatching, patch_match_scores
from .transformer import GeometricTransformer


@dataclass
class CloudTensors:
    """One preprocessed cloud as tensors. With S_0 input points, N fine points, M superpoints, K patch size:

    feats: (S_0, 1) constant input features; pyramid: the KPConv pyramid (both None when
        only the matching head reads the cloud).
    points_f: (N, 3) fine points; points_c: (M, 3) superpoints.
    node_knn_indices: (M, K) long into points_f, shadow N; node_knn_masks: (M, K) bool;
    node_masks: (M,) bool, superpoints with a non-empty patch.
    """

    feats: torch.Tensor | None
    pyramid: PyramidTensors | None
    points_f: torch.Tensor
    points_c: torch.Tensor
    node_knn_indices: torch.Tensor
    node_knn_masks: torch.Tensor
    node_masks: torch.Tensor

    @classmethod
    def from_prepared(cls, cloud: PreparedCloud) -> CloudTensors:
        pyramid = PyramidTensors.from_pyramid(cloud.pyramid)
        return cls(
            feats=torch.ones(len(cloud.pyramid.points[0]), 1),
            pyramid=pyramid,
            points_f=pyramid.points[cloud.fine_stage],
            points_c=pyramid.points[-1],
            node_knn_indices=torch.from_numpy(cloud.patches.node_knn_indices),
            node_knn_masks=torch.from_numpy(cloud.patches.node_knn_masks),
            node_masks=torch.from_numpy(cloud.patches.node_masks),
        )

    @classmethod
    def for_head(cls, points_f: np.ndarray, points_c: np.ndarray, patches: Patches) -> CloudTensors:
        """What the matching head reads, without the pyramid (feats and pyramid are None):
        points_f (N, 3), points_c (M, 3) model units, patches of the fine points."""
        return cls(
            feats=None,
            pyramid=None,
            points_f=torch.from_numpy(np.asarray(points_f, dtype=np.float32)),
            points_c=torch.from_numpy(np.asarray(points_c, dtype=np.float32)),
            node_knn_indices=torch.from_numpy(patches.node_knn_indices),
            node_knn_masks=torch.from_numpy(patches.node_knn_masks),
            node_masks=torch.from_numpy(patches.node_masks),
        )


@dataclass
class MatchingOutput:
    """P superpoint pairs and their patches' fine matching.

    src_node_corr / tgt_node_corr: (P,) long; node_corr_scores: (P,).
    src_patch_points / tgt_patch_points: (P, K, 3); src_patch_masks / tgt_patch_masks: (P, K) bool.
    log_assignment: (P, K + 1, K + 1), Sinkhorn log-probabilities with dustbins.
    """

    src_node_corr: torch.Tensor
    tgt_node_corr: torch.Tensor
    node_corr_scores: torch.Tensor
    src_patch_points: torch.Tensor
    tgt_patch_points: torch.Tensor
    src_patch_masks: torch.Tensor
    tgt_patch_masks: torch.Tensor
    log_assignment: torch.Tensor


@dataclass
class ModelOutput:
    """src_feats_c (M_s, D) / tgt_feats_c (M_t, D): L2-normalised superpoint features; matching: see MatchingOutput."""

    src_feats_c: torch.Tensor
    tgt_feats_c: torch.Tensor
    matching: MatchingOutput


def gather_patches(
    cloud: CloudTensors, feats_f: torch.Tensor, node_indices: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points (P, K, 3), features (P, K, C) and masks (P, K) of the patches of superpoints node_indices (P,)."""
    knn = cloud.node_knn_indices[node_indices]
    padded_points = torch.cat([cloud.points_f, torch.zeros(1, 3, dtype=cloud.points_f.dtype)], dim=0)
    padded_feats = torch.cat([feats_f, torch.zeros(1, feats_f.shape[1], dtype=feats_f.dtype)], dim=0)
    return padded_points[knn], padded_feats[knn], cloud.node_knn_masks[node_indices]


class MatchingHead(nn.Module):
    """Everything after the backbone: geometric transformer, coarse and fine matching.

    The base model f_0 is a backbone plus this head; an AMR step model f_k is this head alone
    (with one-way attention and step conditioning in its transformer config), reading the
    frozen base backbone's features, which can therefore be computed once per scan.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.build_head(config)

    def build_head(self, config: ModelConfig) -> None:
        self.transformer = GeometricTransformer(config.transformer)
        self.coarse_matching = SuperPointMatching(
            config.matching.num_correspondences, config.matching.dual_normalization
        )
        self.optimal_transport = LearnableLogOptimalTransport(config.matching.sinkhorn_iterations)

    def match_features(
        self,
        src: CloudTensors,
        tgt: CloudTensors,
        src_feats_c: torch.Tensor,
        tgt_feats_c: torch.Tensor,
        src_anchor_mask: torch.Tensor | None = None,
        tgt_anchor_mask: torch.Tensor | None = None,
        step_index: torch.Tensor | None = None,
        src_codes: torch.Tensor | None = None,
        tgt_codes: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Geometric transformer, then L2 normalisation: (M_s, D), (M_t, D).

        src_codes (M_s, M_s, c), tgt_codes (M_t, M_t, c): optional precomputed structure-embedding
        codes (`structure_codes`); weight-free, so one computation per scan serves every step."""
        embeddings = [None if codes is None else self.transformer.compute_embedding(cloud.points_c, codes)
                      for cloud, codes in ((src, src_codes), (tgt, tgt_codes))]
        src_feats, tgt_feats = self.transformer(
            src.points_c, tgt.points_c, src_feats_c, tgt_feats_c, src_embedding=embeddings[0],
            tgt_embedding=embeddings[1], src_anchor_mask=src_anchor_mask, tgt_anchor_mask=tgt_anchor_mask,
            step_index=step_index,
        )
        return F.normalize(src_feats, p=2, dim=1), F.normalize(tgt_feats, p=2, dim=1)

    def structure_codes(self, points_c: torch.Tensor) -> torch.Tensor | None:
        """(M, 3) superpoints -> (M, M, c) weight-free structure-embedding codes, or None when this
        head's embedding is not linear in codes (max reduction) and must be computed whole."""
        embedding = self.transformer.embedding
        return embedding.codes(points_c) if embedding.linear else None

    def fine_matching(
        self,
        src: CloudTensors,
        tgt: CloudTensors,
        src_feats_f: torch.Tensor,
        tgt_feats_f: torch.Tensor,
        src_node_corr: torch.Tensor,
        tgt_node_corr: torch.Tensor,
        node_corr_scores: torch.Tensor,
    ) -> MatchingOutput:
        src_points, src_feats, src_masks = gather_patches(src, src_feats_f, src_node_corr)
        tgt_points, tgt_feats, tgt_masks = gather_patches(tgt, tgt_feats_f, tgt_node_corr)
        live = (node_corr_scores > 0).unsqueeze(1)  # padding of the fixed-size top-k matches nothing
        src_masks, tgt_masks = src_masks & live, tgt_masks & live
        scores = patch_match_scores(src_feats, tgt_feats)
        log_assignment = self.optimal_transport(scores, src_masks, tgt_masks)
        return MatchingOutput(src_node_corr, tgt_node_corr, node_corr_scores, src_points, tgt_points,
                              src_masks, tgt_masks, log_assignment)

    def head(
        self,
        src: CloudTensors,
        tgt: CloudTensors,
        src_backbone: tuple[torch.Tensor, torch.Tensor],
        tgt_backbone: tuple[torch.Tensor, torch.Tensor],
        train_node_corr: torch.Tensor | None = None,
        src_anchor_mask: torch.Tensor | None = None,
        tgt_anchor_mask: torch.Tensor | None = None,
        step_index: torch.Tensor | None = None,
        src_codes: torch.Tensor | None = None,
        tgt_codes: torch.Tensor | None = None,
    ) -> ModelOutput:
        """Matches two encoded clouds; *_backbone = (feats_c (M, C_c), feats_f (N, C_f)).

        train_node_corr (P, 2) long: superpoint pairs to refine in training; at inference
        (None) they come from coarse matching. Anchor masks (M_s,), (M_t,) bool and the step
        index () long are read by one-way attention and step conditioning. *_codes: optional
        cached structure-embedding codes (see `match_features`).
        """
        (src_feats_c, src_feats_f), (tgt_feats_c, tgt_feats_f) = src_backbone, tgt_backbone
        src_feats_c, tgt_feats_c = self.match_features(
            src, tgt, src_feats_c, tgt_feats_c, src_anchor_mask, tgt_anchor_mask, step_index, src_codes, tgt_codes
        )
        if train_node_corr is None:
            with torch.no_grad():
                src_corr, tgt_corr, corr_scores = self.coarse_matching(
                    src_feats_c, tgt_feats_c, src.node_masks, tgt.node_masks
                )
        else:
            src_corr, tgt_corr = train_node_corr[:, 0], train_node_corr[:, 1]
            corr_scores = torch.ones(len(train_node_corr))
        matching = self.fine_matching(src, tgt, src_feats_f, tgt_feats_f, src_corr, tgt_corr, corr_scores)
        return ModelOutput(src_feats_c, tgt_feats_c, matching)

    def forward(self, src: CloudTensors, tgt: CloudTensors, src_backbone, tgt_backbone, **kwargs) -> ModelOutput:
        return self.head(src, tgt, src_backbone, tgt_backbone, **kwargs)


class RegistrationModel(MatchingHead):
    """GeoTransformer-style base model f_0 (the prior that the AMR steps refine): backbone + head.

    (Its parameters keep the names backbone.*, transformer.*, optimal_transport.*.)
    """

    def __init__(self, config: ModelConfig) -> None:
        # The backbone is registered first: optimiser states (checkpoints) follow parameter order.
        nn.Module.__init__(self)
        self.config = config
        self.backbone = KPConvFPN(config.backbone)
        self.build_head(config)

    def encode(self, cloud: CloudTensors) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone of one cloud: (feats_c (M, C_c), feats_f (N, C_f)); independent of any partner."""
        return self.backbone(cloud.feats, cloud.pyramid)

    def forward(
        self, src: CloudTensors, tgt: CloudTensors, train_node_corr: torch.Tensor | None = None
    ) -> ModelOutput:
        """Registers src onto tgt. train_node_corr (P, 2) long: superpoint pairs to refine in training;
        at inference (None) they come from coarse matching."""
        return self.head(src, tgt, self.encode(src), self.encode(tgt), train_node_corr)


def matching_to_numpy(matching: MatchingOutput) -> dict[str, np.ndarray]:
    """The fine matching as numpy arrays for numpy LGR: score matrices without dustbins, points, masks."""
    return {
        "score_matrices": matching.log_assignment[:, :-1, :-1].exp().detach().numpy(),
        "src_patch_points": matching.src_patch_points.detach().numpy().astype(np.float64),
        "tgt_patch_points": matching.tgt_patch_points.detach().numpy().astype(np.float64),
        "src_patch_masks": matching.src_patch_masks.numpy(),
        "tgt_patch_masks": matching.tgt_patch_masks.numpy(),
    }
