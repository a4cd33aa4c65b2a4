"""Coarse (superpoint) and fine (point in patch) matching heads.

All of it traces to plain ONNX ops: distances by matmul, masks as multiplications or large
negative finite scores, a fixed top-k size, and a Sinkhorn loop with a fixed trip count
(unrolled by the tracer).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .embedding import is_exporting

# Score given to padded rows/columns of the optimal transport; finite so that
# x - x stays 0 instead of NaN, and exp() of it is exactly 0 in float32.
OT_MASK_VALUE = -1e12


def pairwise_sq_distance(x: Tensor, y: Tensor, normalized: bool = False) -> Tensor:
    """Squared Euclidean distances by matmul, clamped at 0: (N, C), (M, C) -> (N, M).

    normalized: rows of x and y have unit norm, so ||x - y||^2 = 2 - 2 x.y.
    Also works batched: (B, N, C), (B, M, C) -> (B, N, M).
    """
    inner = torch.matmul(x, y.transpose(-1, -2))
    if normalized:
        sq_distances = 2.0 - 2.0 * inner
    else:
        x_sq = (x * x).sum(-1).unsqueeze(-1)  # (..., N, 1)
        y_sq = (y * y).sum(-1).unsqueeze(-2)  # (..., 1, M)
        sq_distances = x_sq - 2.0 * inner + y_sq
    return sq_distances.clamp(min=0.0)


class SuperPointMatching(nn.Module):
    """Top-k superpoint correspondences from feature similarity (inference only).

    Similarity S_ij = exp(-||f_i - f_j||^2); with dual normalisation
    S <- (S / sum_j S_ij) * (S / sum_i S_ij). Masked nodes score 0. The k =
    num_correspondences best entries of the flattened matrix are returned, best first. k is
    fixed, so the graph exports with no shape arithmetic: when N * M < k the tail is padding,
    score 0 at node pair (0, 0); callers drop pairs with corr_scores == 0 (the fine matching
    masks their patches).

    Args:
        num_correspondences: k, the number of superpoint pairs kept.
        dual_normalization: apply the dual normalisation.
    """

    def __init__(self, num_correspondences: int, dual_normalization: bool = True) -> None:
        super().__init__()
        self.num_correspondences = int(num_correspondences)
        self.dual_normalization = dual_normalization

    @torch.no_grad()
    def forward(
        self,
        src_feats: Tensor,
        tgt_feats: Tensor,
        src_masks: Tensor | None = None,
        tgt_masks: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """
        Args:
            src_feats: (N, D), tgt_feats: (M, D) L2-normalised superpoint features.
            src_masks: optional (N,) bool, tgt_masks: optional (M,) bool; True = valid node.

        Returns:
            src_corr_indices: (P,) long, tgt_corr_indices: (P,) long, corr_scores: (P,),
            P = num_correspondences, sorted by decreasing score.
        """
        num_tgt = tgt_feats.shape[0]
        scores = torch.exp(-pairwise_sq_distance(src_feats, tgt_feats, normalized=True))
        if src_masks is not None:
            scores = scores * src_masks.unsqueeze(1).to(scores.dtype)
        if tgt_masks is not None:
            scores = scores * tgt_masks.unsqueeze(0).to(scores.dtype)
        if self.dual_normalization:
            row_sums = scores.sum(1, keepdim=True).clamp(min=1e-12)
            col_sums = scores.sum(0, keepdim=True).clamp(min=1e-12)
            scores = (scores / row_sums) * (scores / col_sums)
        flat = scores.flatten()
        num_pairs = flat.shape[0]
        flat = torch.cat([flat, torch.zeros(self.num_correspondences, dtype=flat.dtype)])
        corr_scores, flat_indices = torch.topk(flat, self.num_correspondences)
        flat_indices = torch.where(flat_indices < num_pairs, flat_indices, torch.zeros_like(flat_indices))
        src_corr_indices = torch.div(flat_indices, num_tgt, rounding_mode="floor")
        tgt_corr_indices = flat_indices - src_corr_indices * num_tgt
        return src_corr_indices, tgt_corr_indices, corr_scores


def patch_match_scores(src_patch_feats: Tensor, tgt_patch_feats: Tensor) -> Tensor:
    """Fine matching scores: (B, K_s, C), (B, K_t, C) -> (B, K_s, K_t) inner products / sqrt(C)."""
    return torch.matmul(src_patch_feats, tgt_patch_feats.transpose(-1, -2)) / math.sqrt(
        src_patch_feats.shape[-1]
    )


def log_domain_sinkhorn(padded: Tensor, log_mu: Tensor, log_nu: Tensor, num_iterations: int
                        ) -> tuple[Tensor, Tensor]:
    """Log-domain Sinkhorn scalings (training and torch inference: stable gradients).

    padded (B, R, C) scores with masked entries at OT_MASK_VALUE; log_mu (B, R), log_nu (B, C)
    log marginals. Returns the log scalings u (B, R), v (B, C), starting from v = 0."""
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(num_iterations):
        u = log_mu - torch.logsumexp(padded + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(padded + u.unsqueeze(2), dim=1)
    return u, v


def scaling_sinkhorn(padded: Tensor, log_mu: Tensor, log_nu: Tensor, num_iterations: int
                     ) -> tuple[Tensor, Tensor]:
    """The same iterates as `log_domain_sinkhorn`, in the exponential (scaling) domain: used
    when exporting, where each iteration is two batched mat-vec products instead of two
    log-sum-exps over the whole (B, R, C) tensor (which made the Sinkhorn loop about 40% of a
    head graph in onnxruntime).

    With G = exp(padded - m), m the largest score of each batch, a = exp(u + m) and
    b = exp(v) follow a = mu / (G b), b = nu / (G^T a). Exact in real arithmetic; in float32 it
    needs every row and column of G to keep one entry above exp(-87) (underflow), which the
    dustbin entries (alpha, always valid) guarantee while the scores stay within about 80 of
    alpha (fine-matching scores span about 13, measured on synth pairs). Padded marginals are
    0, so their scalings are clamped to the smallest normal float instead of 0/0.
    Same shapes and return values as `log_domain_sinkhorn`."""
    tiny = torch.finfo(padded.dtype).tiny
    shift = padded.amax(dim=(1, 2), keepdim=True)  # (B, 1, 1), a valid entry: the dustbins always are
    kernel = torch.exp(padded - shift)  # masked entries are exactly 0
    kernel_t = kernel.transpose(1, 2)
    mu, nu = torch.exp(log_mu).unsqueeze(2), torch.exp(log_nu).unsqueeze(2)  # (B, R, 1), (B, C, 1)
    b = torch.ones_like(nu)
    a = torch.ones_like(mu)
    for _ in range(num_iterations):
        a = mu / torch.matmul(kernel, b).clamp(min=tiny)
        b = nu / torch.matmul(kernel_t, a).clamp(min=tiny)
    u = torch.log(a.clamp(min=tiny)).squeeze(2) - shift.squeeze(2)
    v = torch.log(b.clamp(min=tiny)).squeeze(2)
    return u, v


class LearnableLogOptimalTransport(nn.Module):
    """Log-domain Sinkhorn with a learnable dustbin score (SuperGlue, GeoTransformer).

    The (K_s, K_t) scores get a dustbin row and column filled with `alpha`; the row marginals
    are 1 for each valid source point and n_t (valid target count) for the dustbin row, the
    column marginals 1 for each valid target point and n_s for the dustbin column, all
    divided by n_s + n_t. Padded points get OT_MASK_VALUE scores and OT_MASK_VALUE log
    marginals, so their probability is 0 and they do not disturb the valid ones.
    The output is the log assignment scaled so valid rows/columns sum to 1 (dustbins to n_t,
    n_s).

    Export: the loop runs in the scaling domain (`scaling_sinkhorn`, two mat-vec products per
    iteration) and is unrolled by the tracer; the -1e12 entries stay finite (the export test
    checks padded entries and valid ones against torch's log domain).

    Args:
        num_iterations: fixed number of Sinkhorn iterations (unrolled when traced).
    """

    def __init__(self, num_iterations: int) -> None:
        super().__init__()
        self.num_iterations = int(num_iterations)
        self.alpha = nn.Parameter(torch.tensor(1.0))

    def forward(
        self,
        scores: Tensor,
        src_masks: Tensor | None = None,
        tgt_masks: Tensor | None = None,
    ) -> Tensor:
        """
        Args:
            scores: (B, K_s, K_t) matching scores.
            src_masks: optional (B, K_s) bool, tgt_masks: optional (B, K_t) bool, True = valid.

        Returns:
            (B, K_s + 1, K_t + 1) log assignment; last row/column are the dustbins.
        """
        batch, _, _ = scores.shape
        if src_masks is None:
            src_masks = torch.ones_like(scores[:, :, 0], dtype=torch.bool)
        if tgt_masks is None:
            tgt_masks = torch.ones_like(scores[:, 0, :], dtype=torch.bool)
        dtype = scores.dtype
        true_column = torch.ones_like(src_masks[:, :1])  # (B, 1): the dustbins are always valid
        row_valid = torch.cat([src_masks, true_column], dim=1)  # (B, K_s + 1)
        col_valid = torch.cat([tgt_masks, true_column], dim=1)  # (B, K_t + 1)

        dustbin_col = self.alpha.to(dtype).expand(batch, scores.shape[1], 1)
        padded = torch.cat([scores, dustbin_col], dim=2)  # (B, K_s, K_t + 1)
        dustbin_row = self.alpha.to(dtype).expand(batch, 1, padded.shape[2])
        padded = torch.cat([padded, dustbin_row], dim=1)  # (B, K_s + 1, K_t + 1)
        valid = row_valid.unsqueeze(2) & col_valid.unsqueeze(1)
        padded = torch.where(valid, padded, torch.full_like(padded, OT_MASK_VALUE))

        # Counts clamped so an all-padded side stays finite (its dustbin then takes ~nothing).
        num_src = src_masks.to(dtype).sum(1, keepdim=True).clamp(min=1e-6)  # (B, 1)
        num_tgt = tgt_masks.to(dtype).sum(1, keepdim=True).clamp(min=1e-6)
        norm = -torch.log(num_src + num_tgt)  # (B, 1)
        masked = torch.full_like(row_valid, OT_MASK_VALUE, dtype=dtype)
        log_mu = torch.where(src_masks, norm.expand_as(src_masks), masked[:, :-1])
        log_mu = torch.cat([log_mu, torch.log(num_tgt) + norm], dim=1)  # (B, K_s + 1)
        masked = torch.full_like(col_valid, OT_MASK_VALUE, dtype=dtype)
        log_nu = torch.where(tgt_masks, norm.expand_as(tgt_masks), masked[:, :-1])
        log_nu = torch.cat([log_nu, torch.log(num_src) + norm], dim=1)  # (B, K_t + 1)

        sinkhorn = scaling_sinkhorn if is_exporting() else log_domain_sinkhorn
        u, v = sinkhorn(padded, log_mu, log_nu, self.num_iterations)
        return padded + u.unsqueeze(2) + v.unsqueeze(1) - norm.unsqueeze(2)
