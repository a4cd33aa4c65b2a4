"""Geometric transformer on the superpoints of a source and a target cloud (GeoTransformer).

in_proj (C -> d), then `TransformerConfig.blocks` in order, then out_proj (d -> D):
- "self": geometric self-attention (RPE attention with the cloud's own structure embedding)
  on each cloud, the same layer weights for both clouds;
- "cross": vanilla cross attention, sequential as in GeoTransformer: first the source
  attends to the target, then the target attends to the *updated* source (GeoTransformer
  updates the cloud of its first argument first; ours is src). Same layer for both.
The output is not L2-normalised (the model does it).

AMR's one-way attention (TransformerConfig.one_way) runs inside every cross block and
reuses that block's layer weights, as AMR's released code does (no new parameters):
  (a) "self": non-anchors of each cloud attend to the anchors of the same cloud;
  (b) vanilla cross attention as above;
  (c) "cross": non-anchors of each cloud attend to the anchors of the other cloud.
Anchor rows are never written by (a) or (c). Everything is fixed-size masks ((N,)/(M,)
bool), so the graph has no data-dependent shapes and exports to ONNX. When a cloud has no
anchors the one-way steps that read them leave every row unchanged (AMR skips them).

Step conditioning (TransformerConfig.num_steps > 0): a learned embedding of the step index
k, through one linear map per block, is added to both clouds before each block. The maps
start at zero, so a step model initialised from the base model starts as the base model.

Further block kinds plug in with `register_block_kind`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .attention import RPETransformerLayer, TransformerLayer
from .config import TransformerConfig
from .embedding import GeometricStructureEmbedding, LinearPositionEmbedding

# One-way attention options that the cross block implements.
ONE_WAY_KINDS: frozenset[str] = frozenset({"self", "cross"})


@dataclass
class BlockContext:
    """Per-forward inputs every block may read.

    src_embedding: (N, N, d), tgt_embedding: (M, M, d) structure embeddings, or their factored
        forms (`LinearPositionEmbedding`).
    src_anchor_mask: optional (N,) bool, tgt_anchor_mask: optional (M,) bool (True = anchor).
    """

    src_embedding: Tensor | LinearPositionEmbedding
    tgt_embedding: Tensor | LinearPositionEmbedding
    src_anchor_mask: Tensor | None = None
    tgt_anchor_mask: Tensor | None = None


class TransformerBlock(nn.Module):
    """One entry of `TransformerConfig.blocks`: updates the features of both clouds.

    Args:
        hidden_dim, num_heads, dropout: layer sizes.
        one_way: the model's one-way attention options (a subset of ONE_WAY_KINDS).
    """

    def __init__(
        self, hidden_dim: int, num_heads: int, dropout: float, one_way: tuple[str, ...] = ()
    ) -> None:
        super().__init__()
        self.one_way = tuple(one_way)

    def forward(
        self, src_feats: Tensor, tgt_feats: Tensor, context: BlockContext
    ) -> tuple[Tensor, Tensor]:
        """(N, d), (M, d), context -> updated (N, d), (M, d)."""
        raise NotImplementedError


BLOCK_KINDS: dict[str, type[TransformerBlock]] = {}


def register_block_kind(name: str) -> Callable[[type[TransformerBlock]], type[TransformerBlock]]:
    """Class decorator: make a `TransformerBlock` usable as `name` in TransformerConfig.blocks."""

    def register(block_class: type[TransformerBlock]) -> type[TransformerBlock]:
        if name in BLOCK_KINDS:
            raise ValueError(f"block kind {name!r} is already registered")
        BLOCK_KINDS[name] = block_class
        return block_class

    return register


@register_block_kind("self")
class SelfAttentionBlock(TransformerBlock):
    """Geometric self-attention on each cloud with its own structure embedding."""

    def __init__(
        self, hidden_dim: int, num_heads: int, dropout: float, one_way: tuple[str, ...] = ()
    ) -> None:
        super().__init__(hidden_dim, num_heads, dropout, one_way)
        self.layer = RPETransformerLayer(hidden_dim, num_heads, dropout)

    def forward(
        self, src_feats: Tensor, tgt_feats: Tensor, context: BlockContext
    ) -> tuple[Tensor, Tensor]:
        src_feats = self.layer(src_feats, src_feats, context.src_embedding)
        tgt_feats = self.layer(tgt_feats, tgt_feats, context.tgt_embedding)
        return src_feats, tgt_feats


def one_way_update_mask(query_anchor_mask: Tensor, key_anchor_mask: Tensor) -> Tensor:
    """Rows a one-way step writes: the query cloud's non-anchors, and none at all when the key
    cloud has no anchor (then there is nothing to attend to). (N,), (M,) bool -> (N,) bool."""
    return ~query_anchor_mask & key_anchor_mask.any()


@register_block_kind("cross")
class CrossAttentionBlock(TransformerBlock):
    """Cross attention, src first, then tgt attending to the updated src; with one-way steps
    (a) before and (c) after it when `one_way` asks for them (see the module docstring)."""

    def __init__(
        self, hidden_dim: int, num_heads: int, dropout: float, one_way: tuple[str, ...] = ()
    ) -> None:
        super().__init__(hidden_dim, num_heads, dropout, one_way)
        self.layer = TransformerLayer(hidden_dim, num_heads, dropout)

    def one_way_step(self, query_feats: Tensor, key_feats: Tensor, query_anchor_mask: Tensor,
                     key_anchor_mask: Tensor) -> Tensor:
        """Non-anchor rows of query_feats (N, d) attend to the anchor rows of key_feats (M, d)."""
        return self.layer(query_feats, key_feats, key_mask=key_anchor_mask,
                          update_mask=one_way_update_mask(query_anchor_mask, key_anchor_mask))

    def forward(
        self, src_feats: Tensor, tgt_feats: Tensor, context: BlockContext
    ) -> tuple[Tensor, Tensor]:
        src_anchor_mask, tgt_anchor_mask = context.src_anchor_mask, context.tgt_anchor_mask
        if self.one_way and (src_anchor_mask is None or tgt_anchor_mask is None):
            raise ValueError("one-way attention needs src_anchor_mask and tgt_anchor_mask")
        if "self" in self.one_way:
            src_feats = self.one_way_step(src_feats, src_feats, src_anchor_mask, src_anchor_mask)
            tgt_feats = self.one_way_step(tgt_feats, tgt_feats, tgt_anchor_mask, tgt_anchor_mask)
        src_feats = self.layer(src_feats, tgt_feats)
        tgt_feats = self.layer(tgt_feats, src_feats)
        if "cross" in self.one_way:
            src_feats = self.one_way_step(src_feats, tgt_feats, src_anchor_mask, tgt_anchor_mask)
            tgt_feats = self.one_way_step(tgt_feats, src_feats, tgt_anchor_mask, src_anchor_mask)
        return src_feats, tgt_feats


class StepConditioning(nn.Module):
    """Learned embedding of the step index k in 0..num_steps, one (zero-initialised) linear map
    per block: forward(step_index () long) -> (num_blocks, d) offsets added before each block."""

    def __init__(self, num_steps: int, hidden_dim: int, num_blocks: int) -> None:
        super().__init__()
        self.embedding = nn.Embedding(num_steps + 1, hidden_dim)
        self.per_block = nn.Linear(hidden_dim, num_blocks * hidden_dim)
        nn.init.zeros_(self.per_block.weight)
        nn.init.zeros_(self.per_block.bias)
        self.num_blocks, self.hidden_dim = num_blocks, hidden_dim

    def forward(self, step_index: Tensor) -> Tensor:
        code = torch.relu(self.embedding(step_index.reshape(1)))  # (1, d)
        return self.per_block(code).reshape(self.num_blocks, self.hidden_dim)


class GeometricTransformer(nn.Module):
    """Superpoint feature interaction of GeoTransformer.

    Args:
        config: TransformerConfig (widths, heads, blocks, structure embedding scales,
            one-way attention options, step conditioning).
        one_way: overrides config.one_way when given (must be in ONE_WAY_KINDS).
        embedding_chunk_size: rows per chunk of the angular embedding (None: unchunked); see
            `amr.export.nn.embedding` for the memory formula.
    """

    def __init__(
        self,
        config: TransformerConfig,
        one_way: tuple[str, ...] | None = None,
        embedding_chunk_size: int | None = None,
    ) -> None:
        super().__init__()
        unknown_blocks = [kind for kind in config.blocks if kind not in BLOCK_KINDS]
        if unknown_blocks:
            raise ValueError(f"unknown block kinds {unknown_blocks}; known: {sorted(BLOCK_KINDS)}")
        one_way = tuple(config.one_way if one_way is None else one_way)
        unknown_one_way = [kind for kind in one_way if kind not in ONE_WAY_KINDS]
        if unknown_one_way:
            raise ValueError(
                f"one-way attention {unknown_one_way} is not implemented; "
                f"available: {sorted(ONE_WAY_KINDS)}"
            )
        self.config = config
        self.one_way = tuple(one_way)
        self.embedding = GeometricStructureEmbedding(
            config.hidden_dim,
            config.sigma_d,
            config.sigma_a_deg,
            config.angle_k,
            reduction=config.reduction,
            chunk_size=embedding_chunk_size,
            sinusoid_dim=config.sinusoid_dim or None,
        )
        self.in_proj = nn.Linear(config.input_dim, config.hidden_dim)
        self.blocks = nn.ModuleList(
            BLOCK_KINDS[kind](config.hidden_dim, config.num_heads, config.dropout, self.one_way)
            for kind in config.blocks
        )
        self.out_proj = nn.Linear(config.hidden_dim, config.output_dim)
        self.step_conditioning = (
            StepConditioning(config.num_steps, config.hidden_dim, len(config.blocks))
            if config.num_steps > 0 else None
        )

    def compute_embedding(self, points_c: Tensor, codes: Tensor | None = None):
        """(N, 3) superpoints of one cloud -> its structure embedding: factored (never built as
        (N, N, d)) when the embedding is linear in its codes (mean reduction), else (N, N, d).
        codes: optional precomputed `embedding.codes(points_c)` (weight-free, cacheable per scan)."""
        if self.embedding.linear:
            return self.embedding.factored(points_c, codes)
        return self.embedding(points_c)

    def forward(
        self,
        src_points_c: Tensor,
        tgt_points_c: Tensor,
        src_feats_c: Tensor,
        tgt_feats_c: Tensor,
        src_embedding: Tensor | None = None,
        tgt_embedding: Tensor | None = None,
        src_anchor_mask: Tensor | None = None,
        tgt_anchor_mask: Tensor | None = None,
        step_index: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """
        Args:
            src_points_c: (N, 3), tgt_points_c: (M, 3) superpoints.
            src_feats_c: (N, C), tgt_feats_c: (M, C) backbone features, C = config.input_dim.
            src_embedding: optional precomputed structure embedding, (N, N, d) or factored
                (`compute_embedding`), else computed from src_points_c; tgt_embedding likewise.
            src_anchor_mask: optional (N,) bool, tgt_anchor_mask: optional (M,) bool (True =
                anchor); required when config.one_way is not empty.
            step_index: () long step k, required when config.num_steps > 0.

        Returns:
            src_feats: (N, D), tgt_feats: (M, D), D = config.output_dim, not normalised.
        """
        if src_embedding is None:
            src_embedding = self.compute_embedding(src_points_c)
        if tgt_embedding is None:
            tgt_embedding = self.compute_embedding(tgt_points_c)
        context = BlockContext(src_embedding, tgt_embedding, src_anchor_mask, tgt_anchor_mask)
        src_feats = self.in_proj(src_feats_c)
        tgt_feats = self.in_proj(tgt_feats_c)
        offsets = None
        if self.step_conditioning is not None:
            if step_index is None:
                raise ValueError("this transformer is step-conditioned: pass step_index")
            offsets = self.step_conditioning(step_index)
        for i, block in enumerate(self.blocks):
            if offsets is not None:
                src_feats, tgt_feats = src_feats + offsets[i], tgt_feats + offsets[i]
            src_feats, tgt_feats = block(src_feats, tgt_feats, context)
        return self.out_proj(src_feats), self.out_proj(tgt_feats)
