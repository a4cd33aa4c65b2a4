"""KPConv-FPN building blocks over the points of ONE cloud (features are (N, C), no batch axis)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .kpconv import KPConv

LEAKY_SLOPE = 0.1


def maxpool(feats: Tensor, indices: Tensor) -> Tensor:
    """Max of the support features over each query's neighbours.

    Args:
        feats: (M, C) support features.
        indices: (N, H) int64 indices into the supports; M (shadow) reads a zero row.

    Returns:
        (N, C) pooled features.
    """
    num_queries, num_neighbors = indices.shape
    padded = torch.cat([feats, torch.zeros_like(feats[:1])], dim=0)  # (M+1, C)
    gathered = padded.index_select(0, indices.reshape(-1)).reshape(num_queries, num_neighbors, -1)
    return gathered.max(dim=1).values


def nearest_upsample(feats: Tensor, upsampling: Tensor) -> Tensor:
    """Features of each fine point's nearest coarse point (column 0 of `upsampling`).

    Args:
        feats: (M, C) coarse features.
        upsampling: (N, H) int64 indices into the coarse points, nearest first;
            M (shadow: no coarse point in range) reads a zero row.

    Returns:
        (N, C) upsampled features.
    """
    padded = torch.cat([feats, torch.zeros_like(feats[:1])], dim=0)  # (M+1, C)
    return padded.index_select(0, upsampling[:, 0])


class GroupNormPoints(nn.Module):
    """GroupNorm over the points of one cloud: (N, C) is normalised as a (1, C, N) batch of one.

    Statistics come from that cloud only, so features never depend on another cloud.
    """

    def __init__(self, groups: int, channels: int) -> None:
        super().__init__()
        if channels % groups != 0:
            raise ValueError(
                f"GroupNorm needs channels divisible by groups: {channels} % {groups} != 0"
            )
        self.groups = groups
        self.channels = channels
        self.norm = nn.GroupNorm(groups, channels)

    def forward(self, feats: Tensor) -> Tensor:
        """(N, C) -> (N, C)."""
        feats = feats.transpose(0, 1).unsqueeze(0)  # (1, C, N)
        return self.norm(feats).squeeze(0).transpose(0, 1)


class UnaryBlock(nn.Module):
    """Linear + GroupNorm (+ LeakyReLU(0.1)) applied per point: (N, C_in) -> (N, C_out)."""

    def __init__(
        self, in_channels: int, out_channels: int, groups: int, has_relu: bool = True
    ) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels)
        self.norm = GroupNormPoints(groups, out_channels)
        self.activation = nn.LeakyReLU(LEAKY_SLOPE) if has_relu else nn.Identity()

    def forward(self, feats: Tensor) -> Tensor:
        return self.activation(self.norm(self.linear(feats)))


class LastUnaryBlock(nn.Module):
    """A plain Linear, the output layer: (N, C_in) -> (N, C_out)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels)

    def forward(self, feats: Tensor) -> Tensor:
        return self.linear(feats)


class ConvBlock(nn.Module):
    """KPConv + GroupNorm + LeakyReLU(0.1)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        groups: int,
    ) -> None:
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, kernel_size, radius, sigma)
        self.norm = GroupNormPoints(groups, out_channels)
        self.activation = nn.LeakyReLU(LEAKY_SLOPE)

    def forward(
        self, q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor
    ) -> Tensor:
        """q_points (N, 3), s_points (M, 3), s_feats (M, C_in), neighbor_indices (N, H) -> (N, C_out)."""
        return self.activation(self.norm(self.conv(q_points, s_points, s_feats, neighbor_indices)))


class ResidualBlock(nn.Module):
    """KPConv bottleneck with a shortcut (KPConv-FPN / GeoTransformer "ResidualBlock").

    residual: unary C_in -> C_out/4 (identity if equal), KPConv C_out/4 -> C_out/4
    + GroupNorm + LeakyReLU, unary C_out/4 -> C_out without activation.
    shortcut: the input features (max-pooled over the neighbours when strided),
    then a unary C_in -> C_out without activation unless C_in == C_out.
    Output: LeakyReLU(shortcut + residual).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        groups: int,
        strided: bool = False,
    ) -> None:
        super().__init__()
        if out_channels % 4 != 0:
            raise ValueError(f"ResidualBlock needs out_channels divisible by 4, got {out_channels}")
        mid_channels = out_channels // 4
        self.strided = strided
        if in_channels != mid_channels:
            self.unary_in = UnaryBlock(in_channels, mid_channels, groups)
        else:
            self.unary_in = nn.Identity()
        self.conv = KPConv(mid_channels, mid_channels, kernel_size, radius, sigma)
        self.norm_conv = GroupNormPoints(groups, mid_channels)
        self.unary_out = UnaryBlock(mid_channels, out_channels, groups, has_relu=False)
        if in_channels != out_channels:
            self.unary_shortcut = UnaryBlock(in_channels, out_channels, groups, has_relu=False)
        else:
            self.unary_shortcut = nn.Identity()
        self.activation = nn.LeakyReLU(LEAKY_SLOPE)

    def forward(
        self, q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor
    ) -> Tensor:
        """q_points (N, 3), s_points (M, 3), s_feats (M, C_in), neighbor_indices (N, H) -> (N, C_out).

        Not strided, N == M and the queries are the supports.
        """
        residual = self.unary_in(s_feats)
        residual = self.conv(q_points, s_points, residual, neighbor_indices)
        residual = self.activation(self.norm_conv(residual))
        residual = self.unary_out(residual)
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats
        shortcut = self.unary_shortcut(shortcut)
        return self.activation(shortcut + residual)
