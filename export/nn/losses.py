"""Training losses of GeoTransformer (used unchanged by AMR): overlap-aware circle loss on the
superpoints and the negative log-likelihood of the fine matches. Training only: boolean
indexing and scatter are fine here, none of this is exported.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import LossConfig
from .matching import pairwise_sq_distance

_LOGIT_MASK = -1e9


def _masked_logsumexp(logits: Tensor, masks: Tensor, dim: int) -> Tensor:
    """log sum_{masks} exp(logits) over `dim`; entries outside `masks` are excluded."""
    return torch.logsumexp(
        torch.where(masks, logits, torch.full_like(logits, _LOGIT_MASK)), dim=dim
    )


class OverlapAwareCircleLoss(nn.Module):
    """Overlap-aware circle loss on superpoint features (GeoTransformer section 3.4).

    A pair (i, j) is positive if its patch overlap exceeds `positive_overlap` (weight scaled
    by sqrt(overlap)), negative if its overlap is 0 (not in the ground-truth list). With
    d = ||f_i - f_j||, per row i:

        pos_i = logsumexp_{j positive} log_scale * (d_ij - pos_margin) * w_ij^p,
                w^p = relu(d - pos_optimal) * sqrt(overlap)
        neg_i = logsumexp_{j negative} log_scale * (neg_margin - d_ij) * w_ij^n,
                w^n = relu(neg_optimal - d)
        loss_i = softplus(pos_i + neg_i) / log_scale

    and the same per column. The loss averages the rows (and, separately, the columns) that
    have at least one positive and one negative, then the two directions. The weights w are
    constants in backprop (detached), as in circle loss and GeoTransformer. Unlike
    GeoTransformer's implementation, pairs that are neither positive nor negative are left
    out of the log-sum-exp instead of contributing exp(0) terms.
    Returns 0 (with a graph to the features) when no row or column qualifies.
    """

    def __init__(self, config: LossConfig) -> None:
        super().__init__()
        self.positive_margin = config.positive_margin
        self.negative_margin = config.negative_margin
        self.positive_optimal = config.positive_optimal
        self.negative_optimal = config.negative_optimal
        self.log_scale = config.log_scale
        self.positive_overlap = config.positive_overlap

    def forward(
        self,
        src_feats_c: Tensor,
        tgt_feats_c: Tensor,
        gt_node_corr_indices: Tensor,
        gt_node_corr_overlaps: Tensor,
    ) -> Tensor:
        """
        Args:
            src_feats_c: (N, D), tgt_feats_c: (M, D) L2-normalised superpoint features.
            gt_node_corr_indices: (C, 2) long, [src index, tgt index] of overlapping pairs.
            gt_node_corr_overlaps: (C,) their patch overlap ratios.

        Returns:
            scalar loss.
        """
        sq_distances = pairwise_sq_distance(src_feats_c, tgt_feats_c, normalized=True)
        feat_dists = torch.sqrt(sq_distances.clamp(min=1e-12))  # finite gradient at d = 0

        overlaps = torch.zeros_like(feat_dists, requires_grad=False)
        overlaps = overlaps.index_put(
            (gt_node_corr_indices[:, 0], gt_node_corr_indices[:, 1]),
            gt_node_corr_overlaps.to(overlaps.dtype).detach(),
        )
        pos_masks = overlaps > self.positive_overlap
        neg_masks = overlaps == 0
        row_masks = pos_masks.any(1) & neg_masks.any(1)
        col_masks = pos_masks.any(0) & neg_masks.any(0)
        if not bool(row_masks.any()) and not bool(col_masks.any()):
            return feat_dists.sum() * 0.0

        detached = feat_dists.detach()
        pos_weights = F.relu(detached - self.positive_optimal) * torch.sqrt(overlaps * pos_masks)
        neg_weights = F.relu(self.negative_optimal - detached)
        pos_logits = self.log_scale * (feat_dists - self.positive_margin) * pos_weights
        neg_logits = self.log_scale * (self.negative_margin - feat_dists) * neg_weights

        terms = []
        for dim, masks in ((1, row_masks), (0, col_masks)):
            if bool(masks.any()):
                pos_term = _masked_logsumexp(pos_logits, pos_masks, dim)
                neg_term = _masked_logsumexp(neg_logits, neg_masks, dim)
                losses = F.softplus(pos_term + neg_term) / self.log_scale
                terms.append(losses[masks].mean())
        return torch.stack(terms).mean()


class PointMatchingLoss(nn.Module):
    """Negative log-likelihood of the labelled entries of the fine log assignment."""

    def forward(self, log_assignment: Tensor, gt_assignment: Tensor) -> Tensor:
        """
        Args:
            log_assignment: (B, K_s + 1, K_t + 1) from LearnableLogOptimalTransport.
            gt_assignment: (B, K_s + 1, K_t + 1) bool or 0/1 float labels (`fine_matching_labels`).

        Returns:
            scalar: -mean of log_assignment over the labelled entries (0, with a graph, if none).
        """
        labels = gt_assignment.bool()
        picked = torch.where(labels, log_assignment, torch.zeros_like(log_assignment))
        count = labels.sum()
        if int(count) == 0:
            return log_assignment.sum() * 0.0
        return -picked.sum() / count.to(log_assignment.dtype)


@torch.no_grad()
def fine_matching_labels(
    src_patch_points: Tensor,
    tgt_patch_points: Tensor,
    src_masks: Tensor,
    tgt_masks: Tensor,
    transform: Tensor,
    positive_radius: float,
) -> Tensor:
    """Ground-truth fine assignment of patch pairs, dustbins included.

    A valid source point matches its nearest valid target point if that one lies within
    positive_radius after moving the source by the ground-truth transform. A valid source
    point with no valid target point within the radius is labelled in the dustbin column; a
    valid target point with no valid source point within the radius in the dustbin row.
    (A target point that has a source within the radius but is nobody's nearest gets no
    label.) Padded points get no label.

    Args:
        src_patch_points: (B, K_s, 3), tgt_patch_points: (B, K_t, 3) patch points.
        src_masks: (B, K_s) bool, tgt_masks: (B, K_t) bool; True = real point.
        transform: (4, 4) ground truth mapping source coordinates into the target frame.
        positive_radius: match radius (model units).

    Returns:
        (B, K_s + 1, K_t + 1) bool labels.
    """
    batch, num_src, _ = src_patch_points.shape
    num_tgt = tgt_patch_points.shape[1]
    transform = transform.to(src_patch_points.dtype)
    src_moved = src_patch_points @ transform[:3, :3].T + transform[:3, 3]
    sq_distances = pairwise_sq_distance(src_moved, tgt_patch_points)  # (B, K_s, K_t)
    pair_valid = src_masks.unsqueeze(2) & tgt_masks.unsqueeze(1)
    sq_distances = torch.where(
        pair_valid, sq_distances, torch.full_like(sq_distances, float("inf"))
    )
    within = sq_distances < positive_radius**2

    src_matched = within.any(2)  # (B, K_s)
    tgt_matched = within.any(1)  # (B, K_t)
    nearest = sq_distances.argmin(2)  # (B, K_s)
    matches = F.one_hot(nearest, num_tgt).bool() & src_matched.unsqueeze(2)

    labels = torch.zeros(batch, num_src + 1, num_tgt + 1, dtype=torch.bool, device=src_moved.device)
    labels[:, :num_src, :num_tgt] = matches
    labels[:, :num_src, num_tgt] = src_masks & ~src_matched
    labels[:, num_src, :num_tgt] = tgt_masks & ~tgt_matched
    return labels
