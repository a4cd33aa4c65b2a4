"""Multi-head attention layers of the geometric transformer (post-LN, as GeoTransformer).

One cloud per call and no batch axis: queries are (N, d), keys/values (M, d), relative
position embeddings (N, M, d). Heads are split internally as (H, N, d/H).

Masks (`key_mask`) say which keys a query may attend to. Either
- bool, True = may be attended, or
- float, additive (0 = allowed, MASK_VALUE or less = masked),
of shape (M,) (the same keys for every query) or (N, M) (per query). Masked scores get the
large negative finite MASK_VALUE rather than -inf, so softmax stays finite in torch and ONNX.
A query with no allowed key gets a zero attention message (its weights are zeroed), so it
never averages over masked keys and never produces NaN.

`update_mask` (N,) bool on the transformer layers: rows outside it keep their input features.
Together with `key_mask` this builds AMR's one-way attention with fixed-size masks, e.g.
non-anchor rows attending only to anchor keys: key_mask = anchor_mask, update_mask =
~anchor_mask.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .embedding import LinearPositionEmbedding

MASK_VALUE = -1e9


def key_mask_to_bias(key_mask: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """bool (True = allowed) or additive float mask, (M,) or (N, M) -> additive float bias."""
    if key_mask is None:
        return None
    if key_mask.dtype == torch.bool:
        zeros = torch.zeros(key_mask.shape, dtype=dtype, device=key_mask.device)
        return torch.where(key_mask, zeros, torch.full_like(zeros, MASK_VALUE))
    return key_mask.to(dtype)


def _masked_softmax(scores: Tensor, key_bias: Tensor | None) -> Tensor:
    """Softmax over keys of (H, N, M) scores with an additive (M,) or (N, M) bias.

    Rows whose every key is masked get all-zero weights.
    """
    if key_bias is None:
        return F.softmax(scores, dim=-1)
    weights = F.softmax(scores + key_bias, dim=-1)
    has_key = (key_bias > 0.5 * MASK_VALUE).any(dim=-1, keepdim=True)  # (1,) or (N, 1)
    return weights * has_key.to(weights.dtype)


class _MultiHeadBase(nn.Module):
    """Projections and head bookkeeping shared by the two attention kinds.

    Args:
        d_model: d; num_heads: H (d % H == 0); dropout: on the attention weights.
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
        self.d_model = d_model
        self.num_heads = num_heads
        self.d_head = d_model // num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)
        self.dropout = nn.Dropout(dropout)

    def split_heads(self, x: Tensor) -> Tensor:
        """(N, d) -> (H, N, d/H)."""
        return x.reshape(-1, self.num_heads, self.d_head).transpose(0, 1)

    def merge_heads(self, x: Tensor) -> Tensor:
        """(H, N, d/H) -> (N, d)."""
        return x.transpose(0, 1).reshape(-1, self.d_model)

    def key_scores(self, q: Tensor, input_k: Tensor) -> Tensor:
        """(H, N, d/H) split queries, (M, d) keys -> (H, N, M) unscaled scores q k^T."""
        k = self.split_heads(self.proj_k(input_k))
        return torch.matmul(q, k.transpose(-1, -2))

    def attend(
        self, scores: Tensor, input_v: Tensor, key_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """(H, N, M) unscaled scores, (M, d) values -> hidden (N, d), weights (H, N, M)."""
        scores = scores / math.sqrt(self.d_head)
        weights = _masked_softmax(scores, key_mask_to_bias(key_mask, scores.dtype))
        v = self.split_heads(self.proj_v(input_v))
        hidden = torch.matmul(self.dropout(weights), v)  # (H, N, d/H)
        return self.merge_heads(hidden), weights


class MultiHeadAttention(_MultiHeadBase):
    """Vanilla multi-head attention: softmax(q k^T / sqrt(d/H)) v."""

    def forward(
        self,
        input_q: Tensor,
        input_k: Tensor,
        input_v: Tensor,
        key_mask: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """
        Args:
            input_q: (N, d) query states; input_k, input_v: (M, d) key and value states.
            key_mask: optional (M,) or (N, M), bool (True = allowed) or additive float.

        Returns:
            hidden_states: (N, d); attention_weights: (H, N, M).
        """
        q = self.split_heads(self.proj_q(input_q))
        return self.attend(self.key_scores(q, input_k), input_v, key_mask)


class RPEMultiHeadAttention(_MultiHeadBase):
    """Attention with relative position embedding: softmax((q k^T + q . proj_p(r)) / sqrt(d/H)) v.

    q . proj_p(r_nm) per head is computed without materialising proj_p(r) (N, M, d):
    q_h . (W_h r + b_h) = (W_h^T q_h) . r + q_h . b_h, which costs N M d H instead of
    N M d^2 multiply-adds (d/H = 32 times fewer at d = 128, H = 4) and saves an (N, M, d)
    activation. The parameters are those of the plain nn.Linear `proj_p`.
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__(d_model, num_heads, dropout)
        self.proj_p = nn.Linear(d_model, d_model)

    def position_scores(self, q: Tensor, position_states: Tensor | LinearPositionEmbedding) -> Tensor:
        """(H, N, d/H) split queries, (N, M, d) embedding or its factored form -> (H, N, M)
        scores q . proj_p(r).

        Factored, r = E c + e: q_h . (W_h (E c + e) + b_h) = (E^T W_h^T q_h) . c + q_h . (W_h e
        + b_h), so the scores cost N M c H and the (N, M, d) embedding is never built.
        """
        weight = self.proj_p.weight.view(self.num_heads, self.d_head, self.d_model)  # W_h
        bias = self.proj_p.bias.view(self.num_heads, self.d_head, 1)  # b_h
        q_in_embedding_space = torch.matmul(q, weight)  # (H, N, d): W_h^T q_h
        bias_scores = torch.matmul(q, bias)  # (H, N, 1)
        if isinstance(position_states, LinearPositionEmbedding):
            q_in_code_space = torch.matmul(q_in_embedding_space, position_states.weight)  # (H, N, c)
            bias_scores = bias_scores + torch.matmul(q_in_embedding_space, position_states.bias.unsqueeze(1))
            scores = torch.matmul(position_states.codes, q_in_code_space.permute(1, 2, 0))  # (N, M, H)
            return scores.permute(2, 0, 1) + bias_scores
        # Batched over n: r_n (M, d) @ (d, H) -> (N, M, H).
        scores = torch.matmul(position_states, q_in_embedding_space.permute(1, 2, 0))
        return scores.permute(2, 0, 1) + bias_scores

    def forward(
        self,
        input_q: Tensor,
        input_k: Tensor,
        input_v: Tensor,
        position_states: Tensor,
        key_mask: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """
        Args:
            input_q: (N, d); input_k, input_v: (M, d); position_states: (N, M, d).
            key_mask: optional (M,) or (N, M), bool (True = allowed) or additive float.

        Returns:
            hidden_states: (N, d); attention_weights: (H, N, M).
        """
        q = self.split_heads(self.proj_q(input_q))
        scores = self.key_scores(q, input_k) + self.position_scores(q, position_states)
        return self.attend(scores, input_v, key_mask)


class AttentionLayer(nn.Module):
    """Attention + linear + dropout + residual + LayerNorm (post-LN).

    Args:
        d_model, num_heads, dropout: as `MultiHeadAttention`.
        rpe: use `RPEMultiHeadAttention` (then forward needs position_states).
    """

    def __init__(
        self, d_model: int, num_heads: int, dropout: float = 0.0, rpe: bool = False
    ) -> None:
        super().__init__()
        attention_class = RPEMultiHeadAttention if rpe else MultiHeadAttention
        self.rpe = rpe
        self.attention = attention_class(d_model, num_heads, dropout)
        self.linear = nn.Linear(d_model, d_model)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d_model)

    def forward(
        self,
        input_states: Tensor,
        memory_states: Tensor,
        position_states: Tensor | None = None,
        key_mask: Tensor | None = None,
    ) -> Tensor:
        """(N, d) queries, (M, d) keys = values, optional (N, M, d) embedding -> (N, d)."""
        if self.rpe:
            if position_states is None:
                raise ValueError("an RPE attention layer needs position_states")
            hidden, _ = self.attention(
                input_states, memory_states, memory_states, position_states, key_mask=key_mask
            )
        else:
            hidden, _ = self.attention(
                input_states, memory_states, memory_states, key_mask=key_mask
            )
        hidden = self.dropout(self.linear(hidden))
        return self.norm(hidden + input_states)


class FeedForward(nn.Module):
    """d -> 2d -> d MLP with ReLU, dropout, residual and LayerNorm: (N, d) -> (N, d)."""

    def __init__(self, d_model: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.expand = nn.Linear(d_model, 2 * d_model)
        self.squeeze = nn.Linear(2 * d_model, d_model)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, input_states: Tensor) -> Tensor:
        hidden = self.squeeze(F.relu(self.expand(input_states)))
        return self.norm(self.dropout(hidden) + input_states)


def _apply_update_mask(
    new_states: Tensor, input_states: Tensor, update_mask: Tensor | None
) -> Tensor:
    """Rows with update_mask False keep input_states: (N, d), (N, d), (N,) bool -> (N, d)."""
    if update_mask is None:
        return new_states
    return torch.where(update_mask.unsqueeze(-1), new_states, input_states)


class TransformerLayer(nn.Module):
    """Vanilla attention layer + feed-forward; self attention when memory is the input itself."""

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.attention = AttentionLayer(d_model, num_heads, dropout, rpe=False)
        self.feed_forward = FeedForward(d_model, dropout)

    def forward(
        self,
        input_states: Tensor,
        memory_states: Tensor,
        key_mask: Tensor | None = None,
        update_mask: Tensor | None = None,
    ) -> Tensor:
        """
        Args:
            input_states: (N, d) queries; memory_states: (M, d) keys and values.
            key_mask: optional (M,) or (N, M) key mask (see module docstring).
            update_mask: optional (N,) bool; rows that are False are returned unchanged.

        Returns:
            (N, d) updated states.
        """
        hidden = self.attention(input_states, memory_states, key_mask=key_mask)
        return _apply_update_mask(self.feed_forward(hidden), input_states, update_mask)


class RPETransformerLayer(nn.Module):
    """RPE attention layer + feed-forward (GeoTransformer's geometric self-attention)."""

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.attention = AttentionLayer(d_model, num_heads, dropout, rpe=True)
        self.feed_forward = FeedForward(d_model, dropout)

    def forward(
        self,
        input_states: Tensor,
        memory_states: Tensor,
        position_states: Tensor,
        key_mask: Tensor | None = None,
        update_mask: Tensor | None = None,
    ) -> Tensor:
        """
        Args:
            input_states: (N, d); memory_states: (M, d); position_states: (N, M, d).
            key_mask: optional (M,) or (N, M); update_mask: optional (N,) bool.

        Returns:
            (N, d) updated states.
        """
        hidden = self.attention(input_states, memory_states, position_states, key_mask=key_mask)
        return _apply_update_mask(self.feed_forward(hidden), input_states, update_mask)
