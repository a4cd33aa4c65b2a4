"""Typed configuration of the base network; the bundle manifest and checkpoints carry it."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class BackboneConfig:
    """KPConv-FPN over a `amr.geometry.Pyramid` of `num_stages` stages.

    Stage i runs at voxel_size * 2**i; kernel radius and sigma at stage i are
    (radius_factor, sigma_factor) * voxel_size * 2**i, as GeoTransformer
    (radius 2.5 voxels, sigma 2.0 voxels at the input stage).
    stage_widths[i]: output width of the encoder at stage i (len == num_stages).
    init_dim: width of the first KPConv.
    fine_stage: stage whose decoder output is the fine feature (fine matching level).
    output_dim_f: width of the fine features.
    group_norm_groups: GroupNorm groups, over the points of ONE cloud.
    """

    num_stages: int = 3
    voxel_size: float = 0.05
    input_dim: int = 1
    init_dim: int = 32
    stage_widths: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 15
    radius_factor: float = 2.5
    sigma_factor: float = 2.0
    fine_stage: int = 0
    output_dim_f: int = 64
    group_norm_groups: int = 8


@dataclass(frozen=True)
class TransformerConfig:
    """Geometric transformer on superpoints (GeoTransformer: d 256, 4 heads, [self, cross] x 3).

    sigma_d: distance scale of the structure embedding, in model units (metres at
    the training scale; GeoTransformer uses 0.2 m = one superpoint voxel).
    sigma_a_deg: angle scale in degrees; angle_k: nearest neighbours for the
    triplet angles; reduction over them: "max" or "mean".
    sinusoid_dim: frequencies of the embedding's sinusoidal codes before their
    projection to hidden_dim (0: hidden_dim, as GeoTransformer).
    one_way: AMR's one-way attention inside every cross block, a subset of
    ("self", "cross"): "self" lets non-anchors of a cloud attend to its own
    anchors, "cross" to the other cloud's anchors. Empty for the base model.
    num_steps: step conditioning: a learned embedding of the step index
    0..num_steps added to both clouds before every block (0: none).
    """

    input_dim: int = 256
    hidden_dim: int = 128
    output_dim: int = 128
    num_heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross", "self", "cross", "self", "cross")
    sigma_d: float = 0.2
    sigma_a_deg: float = 15.0
    angle_k: int = 3
    reduction: str = "max"
    dropout: float = 0.0
    sinusoid_dim: int = 0
    one_way: tuple[str, ...] = ()
    num_steps: int = 0


@dataclass(frozen=True)
class MatchingConfig:
    """Coarse-to-fine matching.

    num_correspondences: top-k superpoint pairs at inference (GeoTransformer 256).
    dual_normalization: dual-normalise the superpoint similarity.
    sinkhorn_iterations: log-domain Sinkhorn iterations (GeoTransformer 100).
    max_train_correspondences: ground-truth superpoint pairs sampled per training
        pair (GeoTransformer 128), with overlap above positive_overlap.
    """

    num_correspondences: int = 256
    dual_normalization: bool = True
    sinkhorn_iterations: int = 100
    max_train_correspondences: int = 128
    positive_overlap: float = 0.1


@dataclass(frozen=True)
class LossConfig:
    """Overlap-aware circle loss and point matching loss (GeoTransformer 3DMatch values).

    positive_radius: fine points closer than this under GT are a match (model units).
    """

    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1
    positive_radius: float = 0.05
    weight_coarse: float = 1.0
    weight_fine: float = 1.0


@dataclass(frozen=True)
class ModelConfig:
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        def build(kind, values):
            values = dict(values)
            for key, value in values.items():
                if isinstance(value, list):
                    values[key] = tuple(value)
            return kind(**values)

        return cls(
            backbone=build(BackboneConfig, data.get("backbone", {})),
            transformer=build(TransformerConfig, data.get("transformer", {})),
            matching=build(MatchingConfig, data.get("matching", {})),
            loss=build(LossConfig, data.get("loss", {})),
        )
