"""Geometric transformer on the superpoints of a source and a target cloud (GeoTransformer).

in_proj (C -> d), then `TransformerConfig.blocks` in order, then out_proj (d -> D):
- "self": geometric self-attention (RPE attention with the cloud's own structure embedding)
  on each cloud, the same layer weights for both clouds;
- "cross": vanilla cross attention, sequential as in GeoTransformer: first the source
  attends to the target, then the target attends to the *updated* source (GeoTransformer
  updates the cloud of its first argument first; ours is src). Same layer for both.
The output is not L2-normalised (the model does it).

Extension points for AMR's one-way attention (a later issue, not implemented here):
- every block kind is a `TransformerBlock` subclass registered in `BLOCK_KINDS` by
  `register_block_kind`; each block sees a `BlockContext` holding the structure embeddings
  and the optional anchor masks, and gets the model's `one_way` option at construction, so
  a cross block can add one-way steps that reuse its own layer weights (as AMR does) by
  calling its layer with key_mask = anchors and update_mask = non-anchors;
- `ONE_WAY_KINDS` lists the one-way options that are implemented (none yet), e.g.
  "self" (non-anchors attend to their own cloud's anchors) and "cross" (to the other
  cloud's anchors). All masks are fixed-size (N,)/(M,) bool tensors, so the graph exports.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor, nn

from .attention import RPETransformerLayer, TransformerLayer
from .config import TransformerConfig
from .embedding import GeometricStructureEmbedding

# One-way attention options that blocks implement; empty until AMR's one-way issue lands.
ONE_WAY_KINDS: frozenset[str] = frozenset()


@dataclass
class BlockContext:
    """Per-forward inputs every block may read.

    src_embedding: (N, N, d), tgt_embedding: (M, M, d) structure embeddings.
    src_anchor_mask: optional (N,) bool, tgt_anchor_mask: optional (M,) bool (True = anchor).
    """

    src_embedding: Tensor
    tgt_embedding: Tensor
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


@register_block_kind("cross")
class CrossAttentionBlock(TransformerBlock):
    """Vanilla cross attention: src attends to tgt, then tgt attends to the updated src."""

    def __init__(
        self, hidden_dim: int, num_heads: int, dropout: float, one_way: tuple[str, ...] = ()
    ) -> None:
        super().__init__(hidden_dim, num_heads, dropout, one_way)
        self.layer = TransformerLayer(hidden_dim, num_heads, dropout)

    def forward(
        self, src_feats: Tensor, tgt_feats: Tensor, context: BlockContext
    ) -> tuple[Tensor, Tensor]:
        src_feats = self.layer(src_feats, tgt_feats)
        tgt_feats = self.layer(tgt_feats, src_feats)
        return src_feats, tgt_feats


class GeometricTransformer(nn.Module):
    """Superpoint feature interaction of GeoTransformer.

    Args:
        config: TransformerConfig (widths, heads, blocks, structure embedding scales).
        one_way: one-way attention options (must be in ONE_WAY_KINDS; empty by default).
        embedding_chunk_size: rows per chunk of the angular embedding (None: unchunked); see
            `export.nn.embedding` for the memory formula.
    """

    def __init__(
        self,
        config: TransformerConfig,
        one_way: tuple[str, ...] = (),
        embedding_chunk_size: int | None = None,
    ) -> None:
        super().__init__()
        unknown_blocks = [kind for kind in config.blocks if kind not in BLOCK_KINDS]
        if unknown_blocks:
            raise ValueError(f"unknown block kinds {unknown_blocks}; known: {sorted(BLOCK_KINDS)}")
        unknown_one_way = [kind for kind in one_way if kind not in ONE_WAY_KINDS]
        if unknown_one_way:
            raise NotImplementedError(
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

    def compute_embedding(self, points_c: Tensor) -> Tensor:
        """(N, 3) superpoints of one cloud -> (N, N, d) structure embedding (cacheable per scan)."""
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
    ) -> tuple[Tensor, Tensor]:
        """
        Args:
            src_points_c: (N, 3), tgt_points_c: (M, 3) superpoints.
            src_feats_c: (N, C), tgt_feats_c: (M, C) backbone features, C = config.input_dim.
            src_embedding: optional precomputed (N, N, d) structure embedding (else computed
                from src_points_c); tgt_embedding likewise (M, M, d).
            src_anchor_mask: optional (N,) bool, tgt_anchor_mask: optional (M,) bool; read
                only by one-way attention blocks (none are implemented yet).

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
        for block in self.blocks:
            src_feats, tgt_feats = block(src_feats, tgt_feats, context)
        return self.out_proj(src_feats), self.out_proj(tgt_feats)
