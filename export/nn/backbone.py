"""KPConv-FPN backbone of one cloud: coarse superpoint features and fine point features.

GeoTransformer's 3DMatch backbone is the 4-stage instance (init_dim 64, widths
128/256/512/1024, fine_stage 1, output_dim_f 256). The forward takes ONE cloud;
every normalisation runs over that cloud's points only, so a scan's features
never depend on its partner and can be cached per scan.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .blocks import ConvBlock, LastUnaryBlock, ResidualBlock, UnaryBlock, nearest_upsample
from .config import BackboneConfig
from .inputs import PyramidTensors


def count_parameters(module: nn.Module) -> int:
    """Number of scalar parameters of `module` (trainable or not; buffers excluded)."""
    return sum(p.numel() for p in module.parameters())


def stage_radius(config: BackboneConfig, stage: int) -> float:
    """KPConv kernel radius at `stage`: radius_factor * voxel_size * 2**stage."""
    return config.radius_factor * config.voxel_size * 2.0**stage


def stage_sigma(config: BackboneConfig, stage: int) -> float:
    """KPConv influence distance at `stage`: sigma_factor * voxel_size * 2**stage."""
    return config.sigma_factor * config.voxel_size * 2.0**stage


def validate_config(config: BackboneConfig) -> None:
    """Raises ValueError with the reason when `config` does not describe a KPConv-FPN."""
    if config.num_stages < 1:
        raise ValueError(f"num_stages must be >= 1, got {config.num_stages}")
    if len(config.stage_widths) != config.num_stages:
        raise ValueError(
            f"stage_widths needs one width per stage: {config.num_stages} stages, "
            f"{len(config.stage_widths)} widths {config.stage_widths}"
        )
    if config.stage_widths[0] != 2 * config.init_dim:
        raise ValueError(
            f"stage_widths[0] must be 2 * init_dim (stage 0 is ConvBlock(input_dim, init_dim) + "
            f"ResidualBlock(init_dim, 2 * init_dim)): got stage_widths[0]={config.stage_widths[0]}, "
            f"init_dim={config.init_dim}"
        )
    if not 0 <= config.fine_stage < config.num_stages:
        raise ValueError(
            f"fine_stage must be in [0, {config.num_stages - 1}], got {config.fine_stage}"
        )
    groups = config.group_norm_groups
    widths = (config.init_dim, *config.stage_widths, *(w // 4 for w in config.stage_widths))
    for width in widths:
        if width % groups != 0:
            raise ValueError(
                f"every block width must be divisible by group_norm_groups={groups}: "
                f"{width} is not (widths {config.stage_widths}, init_dim {config.init_dim})"
            )
    for width in config.stage_widths:
        if width % 4 != 0:
            raise ValueError(f"stage widths must be divisible by 4 (bottleneck), got {width}")


class KPConvFPN(nn.Module):
    """KPConv encoder over `num_stages` stages and a nearest-upsampling decoder down to `fine_stage`.

    Encoder stage 0: ConvBlock(input_dim, init_dim), ResidualBlock(init_dim, w_0).
    Encoder stage i > 0: strided ResidualBlock(w_{i-1}, w_{i-1}) at stage i-1's
    radius pooling stage i-1 into stage i (subsampling[i-1]), then
    ResidualBlock(w_{i-1}, w_i) and ResidualBlock(w_i, w_i) at stage i's radius.
    Decoder, from the coarsest stage down to fine_stage: upsample to stage i,
    concatenate stage i's encoder features, UnaryBlock to w_i; the step at
    fine_stage is a LastUnaryBlock to output_dim_f. With fine_stage the
    coarsest stage, the fine features are a LastUnaryBlock on the coarse ones.
    """

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        validate_config(config)
        self.config = config
        widths = config.stage_widths
        groups = config.group_norm_groups
        kernel_size = config.kernel_size

        def conv_args(stage: int) -> tuple[int, float, float, int]:
            return kernel_size, stage_radius(config, stage), stage_sigma(config, stage), groups

        self.encoders = nn.ModuleList()
        self.encoders.append(
            nn.ModuleList(
                [
                    ConvBlock(config.input_dim, config.init_dim, *conv_args(0)),
                    ResidualBlock(config.init_dim, widths[0], *conv_args(0)),
                ]
            )
        )
        for stage in range(1, config.num_stages):
            previous = widths[stage - 1]
            self.encoders.append(
                nn.ModuleList(
                    [
                        ResidualBlock(previous, previous, *conv_args(stage - 1), strided=True),
                        ResidualBlock(previous, widths[stage], *conv_args(stage)),
                        ResidualBlock(widths[stage], widths[stage], *conv_args(stage)),
                    ]
                )
            )

        # decoders[j] runs at stage num_stages - 2 - j.
        self.decoders = nn.ModuleList()
        latent_width = widths[-1]
        for stage in range(config.num_stages - 2, config.fine_stage - 1, -1):
            in_width = latent_width + widths[stage]
            if stage == config.fine_stage:
                self.decoders.append(LastUnaryBlock(in_width, config.output_dim_f))
            else:
                self.decoders.append(UnaryBlock(in_width, widths[stage], groups))
            latent_width = widths[stage]
        if config.fine_stage == config.num_stages - 1:
            self.fine_head: nn.Module | None = LastUnaryBlock(widths[-1], config.output_dim_f)
        else:
            self.fine_head = None

    def forward(self, feats: Tensor, pyramid: PyramidTensors) -> tuple[Tensor, Tensor]:
        """Features of one cloud.

        Args:
            feats: (S_0, input_dim) input features of the stage-0 points (GeoTransformer: ones).
            pyramid: that cloud's pyramid, `num_stages` stages.

        Returns:
            feats_c: (S_last, stage_widths[-1]) coarse (superpoint) features.
            feats_f: (S_fine, output_dim_f) fine features at stage fine_stage.
        """
        num_stages = self.config.num_stages
        if pyramid.num_stages != num_stages:
            raise ValueError(f"backbone has {num_stages} stages, pyramid has {pyramid.num_stages}")
        points = pyramid.points
        encoder_feats = []
        for stage, blocks in enumerate(self.encoders):
            head, rest = blocks[0], blocks[1:]
            if stage == 0:
                feats = head(points[0], points[0], feats, pyramid.neighbors[0])
            else:  # strided: pool stage - 1 into stage
                feats = head(
                    points[stage], points[stage - 1], feats, pyramid.subsampling[stage - 1]
                )
            for block in rest:
                feats = block(points[stage], points[stage], feats, pyramid.neighbors[stage])
            encoder_feats.append(feats)

        feats_c = encoder_feats[-1]
        if self.fine_head is not None:
            return feats_c, self.fine_head(feats_c)
        latent = feats_c
        for j, decoder in enumerate(self.decoders):
            stage = num_stages - 2 - j
            latent = nearest_upsample(latent, pyramid.upsampling[stage])
            latent = decoder(torch.cat([latent, encoder_feats[stage]], dim=1))
        return feats_c, latent


class FlatInputKPConvFPN(nn.Module):
    """`KPConvFPN` taking flat tensors, for tracing and ONNX export.

    forward(feats, points_0.., neighbors_0.., subsampling_0.., upsampling_f..)
    -> (feats_c, feats_f), named by `input_names()` / `output_names()`; build the
    inputs with `flat_inputs(feats, pyramid)`. Only the upsampling matrices the
    decoder reads are inputs (stages fine_stage .. num_stages - 2): an exporter
    prunes unused graph inputs, so listing the others would give names the
    exported graph does not have.
    """

    def __init__(self, backbone: KPConvFPN) -> None:
        super().__init__()
        self.backbone = backbone
        self.num_stages = backbone.config.num_stages
        self.upsampling_stages = tuple(range(backbone.config.fine_stage, self.num_stages - 1))

    def flat_inputs(self, feats: Tensor, pyramid: PyramidTensors) -> tuple[Tensor, ...]:
        """The forward arguments for one cloud, in `input_names()` order."""
        upsampling = [pyramid.upsampling[i] for i in self.upsampling_stages]
        return (feats, *pyramid.points, *pyramid.neighbors, *pyramid.subsampling, *upsampling)

    def forward(self, feats: Tensor, *pyramid_tensors: Tensor) -> tuple[Tensor, Tensor]:
        s = self.num_stages
        expected = 3 * s - 1 + len(self.upsampling_stages)
        if len(pyramid_tensors) != expected:
            raise ValueError(f"expected {expected} pyramid tensors, got {len(pyramid_tensors)}")
        upsampling: list = [None] * (s - 1)  # stages below fine_stage are never read
        for stage, tensor in zip(self.upsampling_stages, pyramid_tensors[3 * s - 1 :], strict=True):
            upsampling[stage] = tensor
        pyramid = PyramidTensors(
            points=list(pyramid_tensors[:s]),
            neighbors=list(pyramid_tensors[s : 2 * s]),
            subsampling=list(pyramid_tensors[2 * s : 3 * s - 1]),
            upsampling=upsampling,
        )
        return self.backbone(feats, pyramid)

    def input_names(self) -> list[str]:
        s = range(self.num_stages)
        names = ["feats", *(f"points_{i}" for i in s), *(f"neighbors_{i}" for i in s)]
        names += [f"subsampling_{i}" for i in s[:-1]]
        names += [f"upsampling_{i}" for i in self.upsampling_stages]
        return names

    @staticmethod
    def output_names() -> list[str]:
        return ["feats_c", "feats_f"]

    def _row_counts(self) -> list[int]:
        """Per input (after feats): the stage whose point count is its number of rows."""
        s = range(self.num_stages)
        return [*s, *s, *(i + 1 for i in s[:-1]), *self.upsampling_stages]

    def dynamic_shapes(self) -> tuple:
        """`dynamic_shapes` for the torch.export-based exporter (`torch.onnx.export(..., dynamo=True)`).

        One Dim per stage shared by every tensor with that many rows; the varargs
        of `forward` are one nested tuple, as torch.export expects.
        """
        from torch.export import Dim

        sizes = [Dim(f"S_{i}", min=2) for i in range(self.num_stages)]
        return ({0: sizes[0]}, tuple({0: sizes[i]} for i in self._row_counts()))

    def dynamic_axes(self) -> dict[str, dict[int, str]]:
        """`dynamic_axes` for the TorchScript exporter (`torch.onnx.export(..., dynamo=False)`).

        Point counts (axis 0, named S_i) are dynamic; neighbour widths and channels
        are fixed by the bundle, so the runtime rejects matrices cut to other limits.
        """
        names = self.input_names()
        axes = {"feats": {0: "S_0"}}
        axes.update(
            {name: {0: f"S_{i}"} for name, i in zip(names[1:], self._row_counts(), strict=True)}
        )
        axes["feats_c"] = {0: f"S_{self.num_stages - 1}"}
        axes["feats_f"] = {0: f"S_{self.backbone.config.fine_stage}"}
        return axes
