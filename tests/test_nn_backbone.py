"""KPConv-FPN backbone: kernel points, KPConv against an explicit reference, blocks, backbone, ONNX."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from conftest import structured_cloud

from amr.export.nn.backbone import FlatInputKPConvFPN, KPConvFPN, count_parameters
from amr.export.nn.blocks import GroupNormPoints, ResidualBlock, maxpool, nearest_upsample
from amr.export.nn.config import BackboneConfig
from amr.export.nn.inputs import PyramidTensors
from amr.export.nn.kpconv import KERNEL_EXTENT_RATIO, KPConv, kernel_points
from amr.geometry import PyramidConfig, build_pyramid, calibrate_neighbor_limits, grid_subsample

VOXEL = 0.05
# Narrow widths keep the tests fast; the structure is the one of the defaults.
SMALL = BackboneConfig(init_dim=8, stage_widths=(16, 32, 64), output_dim_f=16, group_norm_groups=4)


def make_cloud(seed: int, n: int, scale: float = 1.0) -> np.ndarray:
    points = structured_cloud(np.random.default_rng(seed), n) * scale
    return grid_subsample(points.astype(np.float32), VOXEL)


@pytest.fixture(scope="module")
def clouds() -> tuple[np.ndarray, np.ndarray]:
    return make_cloud(1, 1200), make_cloud(2, 1800, scale=1.3)


@pytest.fixture(scope="module")
def pyramid_config(clouds) -> PyramidConfig:
    limits = calibrate_neighbor_limits(clouds, VOXEL, 3)
    return PyramidConfig(VOXEL, 3, limits)


@pytest.fixture(scope="module")
def pyramids(clouds, pyramid_config) -> tuple[PyramidTensors, PyramidTensors]:
    return tuple(PyramidTensors.from_pyramid(build_pyramid(c, pyramid_config)) for c in clouds)


def ones(pyramid: PyramidTensors) -> torch.Tensor:
    return torch.ones(pyramid.lengths()[0], 1)


def small_backbone(config: BackboneConfig = SMALL, seed: int = 0) -> KPConvFPN:
    torch.manual_seed(seed)
    return KPConvFPN(config).eval()


# ---------------------------------------------------------------- inputs


def test_pyramid_tensors_share_numpy_memory(clouds, pyramid_config):
    pyramid = build_pyramid(clouds[0], pyramid_config)
    tensors = PyramidTensors.from_pyramid(pyramid)
    assert tensors.num_stages == 3 and tensors.lengths() == pyramid.lengths()
    assert np.shares_memory(tensors.points[0].numpy(), pyramid.points[0])
    assert np.shares_memory(tensors.neighbors[1].numpy(), pyramid.neighbors[1])
    assert tensors.points[0].dtype == torch.float32 and tensors.upsampling[0].dtype == torch.int64
    moved = tensors.to("cpu")
    assert all(torch.equal(a, b) for a, b in zip(moved.flatten(), tensors.flatten(), strict=True))
    flat = tensors.flatten()
    assert len(flat) == len(PyramidTensors.flat_names(3)) == 10


# ---------------------------------------------------------------- kernel points


def test_kernel_points_deterministic_in_unit_ball_with_centre():
    first, second = kernel_points(15), kernel_points(15)
    np.testing.assert_array_equal(first, second)
    assert first.shape == (15, 3)
    np.testing.assert_array_equal(first[0], 0.0)
    radii = np.linalg.norm(first, axis=1)
    assert radii.max() <= 1.0 + 1e-12
    assert radii[1:].min() > 0.9  # 14 points on one shell near radius 1
    distances = np.linalg.norm(first[:, None] - first[None], axis=-1) + 10 * np.eye(15)
    assert distances.min() > 0.7  # spread out, no two points together
    assert not np.allclose(kernel_points(15, seed=1), first)
    assert kernel_points(1).shape == (1, 3)
    assert kernel_points(5, dimension=2).shape == (5, 2)


def test_kpconv_kernel_is_a_scaled_buffer():
    conv = KPConv(4, 8, 15, radius=0.125, sigma=0.1)
    assert "kernel_points" in dict(conv.named_buffers())
    assert "kernel_points" in conv.state_dict()
    expected = kernel_points(15) * KERNEL_EXTENT_RATIO * 0.125
    np.testing.assert_allclose(conv.kernel_points.numpy(), expected, rtol=1e-6, atol=1e-8)
    assert conv.weights.shape == (15, 4, 8)


# ---------------------------------------------------------------- KPConv


def reference_kpconv(conv: KPConv, q_points, s_points, s_feats, neighbor_indices) -> np.ndarray:
    """KPConv written point by point, neighbour by neighbour, kernel point by kernel point."""
    kernel = conv.kernel_points.double().numpy()
    weights = conv.weights.detach().double().numpy()
    q_points, s_points = q_points.double().numpy(), s_points.double().numpy()
    s_feats, neighbor_indices = s_feats.double().numpy(), neighbor_indices.numpy()
    out = np.zeros((len(q_points), conv.out_channels))
    for n, query in enumerate(q_points):
        count = 0
        for m in neighbor_indices[n]:
            if m == len(s_points):  # shadow
                continue
            count += s_feats[m].sum() > 0
            offset = s_points[m] - query
            for k, kernel_point in enumerate(kernel):
                influence = max(0.0, 1.0 - np.linalg.norm(offset - kernel_point) / conv.sigma)
                out[n] += influence * s_feats[m] @ weights[k]
        out[n] /= max(count, 1)
    return out


def random_neighbors(rng, q_points, s_points, radius, width) -> torch.Tensor:
    """(N, width) nearest supports within radius, shadow-padded (an explicit, slow search)."""
    rows = []
    for query in q_points.numpy():
        distances = np.linalg.norm(s_points.numpy() - query, axis=1)
        order = [int(i) for i in np.argsort(distances) if distances[i] <= radius][:width]
        rows.append(order + [len(s_points)] * (width - len(order)))
    return torch.tensor(rows, dtype=torch.int64)


def test_kpconv_matches_explicit_reference():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    s_points = torch.from_numpy(rng.uniform(0, 0.3, (40, 3)).astype(np.float32))
    q_points = s_points[:7] + 0.01
    s_feats = torch.from_numpy(rng.normal(size=(40, 5)).astype(np.float32))  # some rows sum < 0
    neighbor_indices = random_neighbors(rng, q_points, s_points, radius=0.15, width=12)
    assert (neighbor_indices == 40).any()  # the test covers shadow entries
    conv = KPConv(5, 6, 15, radius=0.125, sigma=0.1)
    out = conv(q_points, s_points, s_feats, neighbor_indices)
    assert out.shape == (7, 6)
    expected = reference_kpconv(conv, q_points, s_points, s_feats, neighbor_indices)
    np.testing.assert_allclose(out.detach().numpy(), expected, rtol=1e-4, atol=1e-5)


def test_kpconv_bias_and_isolated_query():
    conv = KPConv(3, 4, 15, radius=0.125, sigma=0.1, bias=True)
    s_points, s_feats = torch.rand(5, 3), torch.rand(5, 3)
    lonely = torch.full((1, 6), 5, dtype=torch.int64)  # only shadows
    out = conv(torch.zeros(1, 3), s_points, s_feats, lonely)
    torch.testing.assert_close(out, conv.bias.detach().unsqueeze(0))


def test_kpconv_ignores_shadow_neighbours():
    rng = np.random.default_rng(3)
    torch.manual_seed(3)
    s_points = torch.from_numpy(rng.uniform(0, 0.3, (30, 3)).astype(np.float32))
    s_feats = torch.from_numpy(rng.uniform(0.1, 1.0, (30, 4)).astype(np.float32))
    neighbor_indices = random_neighbors(rng, s_points[:6], s_points, radius=0.12, width=8)
    conv = KPConv(4, 5, 15, radius=0.125, sigma=0.1)
    out = conv(s_points[:6], s_points, s_feats, neighbor_indices)
    # More shadow columns change nothing, not even the neighbour count.
    wider = torch.cat([neighbor_indices, torch.full((6, 5), 30, dtype=torch.int64)], dim=1)
    torch.testing.assert_close(conv(s_points[:6], s_points, s_feats, wider), out)
    # Supports nobody points at (what the shadow could alias) do not matter either.
    used = torch.zeros(31, dtype=torch.bool)
    used[neighbor_indices.reshape(-1)] = True
    moved_points, moved_feats = s_points.clone(), s_feats.clone()
    moved_points[~used[:30]] += 0.05
    moved_feats[~used[:30]] = 7.0
    torch.testing.assert_close(conv(s_points[:6], moved_points, moved_feats, neighbor_indices), out)


# ---------------------------------------------------------------- blocks


def test_maxpool_and_nearest_upsample_pick_rows():
    feats = torch.tensor([[1.0, -2.0], [3.0, -1.0], [-5.0, 4.0]])
    indices = torch.tensor([[0, 1, 3], [2, 3, 3], [3, 3, 3], [2, 0, 1]])
    expected = torch.tensor([[3.0, 0.0], [0.0, 4.0], [0.0, 0.0], [3.0, 4.0]])  # shadow row = zeros
    torch.testing.assert_close(maxpool(feats, indices), expected)
    upsampling = torch.tensor([[2, 0], [0, 1], [3, 3], [1, 2]])
    expected = torch.tensor([[-5.0, 4.0], [1.0, -2.0], [0.0, 0.0], [3.0, -1.0]])  # column 0 only
    torch.testing.assert_close(nearest_upsample(feats, upsampling), expected)


def test_group_norm_points_normalises_over_points():
    norm = GroupNormPoints(2, 4)
    feats = torch.randn(50, 4) * 3 + 5
    out = norm(feats)
    assert out.shape == (50, 4)
    groups = out.reshape(50, 2, 2).permute(1, 0, 2).reshape(2, -1)
    torch.testing.assert_close(groups.mean(dim=1), torch.zeros(2), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="divisible"):
        GroupNormPoints(3, 4)


def test_strided_residual_block_shapes(pyramids):
    pyramid = pyramids[0]
    block = ResidualBlock(16, 16, 15, 0.125, 0.1, groups=4, strided=True)
    feats = torch.randn(pyramid.lengths()[0], 16)
    out = block(pyramid.points[1], pyramid.points[0], feats, pyramid.subsampling[0])
    assert out.shape == (pyramid.lengths()[1], 16)
    assert isinstance(block.unary_shortcut, torch.nn.Identity)


# ---------------------------------------------------------------- backbone


@pytest.mark.parametrize(
    "config",
    [
        SMALL,
        BackboneConfig(),  # the defaults
        BackboneConfig(
            init_dim=8,
            stage_widths=(16, 32, 64),
            output_dim_f=24,
            group_norm_groups=4,
            fine_stage=1,
        ),
        BackboneConfig(
            init_dim=8,
            stage_widths=(16, 32, 64),
            output_dim_f=24,
            group_norm_groups=4,
            fine_stage=2,
        ),
    ],
    ids=["small", "defaults", "fine1", "fine-coarsest"],
)
def test_backbone_output_shapes(pyramids, config):
    pyramid = pyramids[0]
    with torch.no_grad():
        feats_c, feats_f = small_backbone(config)(ones(pyramid), pyramid)
    lengths = pyramid.lengths()
    assert feats_c.shape == (lengths[-1], config.stage_widths[-1])
    assert feats_f.shape == (lengths[config.fine_stage], config.output_dim_f)
    assert torch.isfinite(feats_c).all() and torch.isfinite(feats_f).all()
    assert feats_f.std() > 0


def test_backbone_four_stages_and_one_stage(clouds):
    cloud = clouds[0]
    for num_stages, widths in ((4, (16, 32, 64, 128)), (1, (16,))):
        limits = calibrate_neighbor_limits([cloud], VOXEL, num_stages)
        pyramid = PyramidTensors.from_pyramid(
            build_pyramid(cloud, PyramidConfig(VOXEL, num_stages, limits))
        )
        fine_stage = min(1, num_stages - 1)
        config = BackboneConfig(
            num_stages=num_stages,
            init_dim=8,
            stage_widths=widths,
            fine_stage=fine_stage,
            output_dim_f=16,
            group_norm_groups=4,
        )
        with torch.no_grad():
            feats_c, feats_f = small_backbone(config)(ones(pyramid), pyramid)
        assert feats_c.shape == (pyramid.lengths()[-1], widths[-1])
        assert feats_f.shape == (pyramid.lengths()[fine_stage], 16)


def test_geotransformer_sized_backbone_has_its_parameter_count():
    config = BackboneConfig(
        num_stages=4,
        voxel_size=0.025,
        init_dim=64,
        stage_widths=(128, 256, 512, 1024),
        fine_stage=1,
        output_dim_f=256,
        group_norm_groups=32,
    )
    # GeoTransformer's 3DMatch KPConv-FPN counts 6.01 M parameters.
    assert count_parameters(KPConvFPN(config)) == 6_008_384


def test_backbone_rejects_inconsistent_configs(pyramids):
    with pytest.raises(ValueError, match="2 \\* init_dim"):
        KPConvFPN(BackboneConfig(init_dim=16, stage_widths=(64, 128, 256)))
    with pytest.raises(ValueError, match="one width per stage"):
        KPConvFPN(BackboneConfig(stage_widths=(64, 128)))
    with pytest.raises(ValueError, match="fine_stage"):
        KPConvFPN(BackboneConfig(fine_stage=3))
    with pytest.raises(ValueError, match="group_norm_groups"):
        KPConvFPN(BackboneConfig(group_norm_groups=12))
    four_stages = BackboneConfig(
        num_stages=4, init_dim=8, stage_widths=(16, 32, 64, 128), group_norm_groups=4
    )
    with pytest.raises(ValueError, match="stages"):
        KPConvFPN(four_stages)(ones(pyramids[0]), pyramids[0])


def test_features_of_a_cloud_never_depend_on_another(pyramids):
    first, second = pyramids
    backbone = small_backbone()
    with torch.no_grad():
        alone = backbone(ones(first), first)
        backbone(ones(second), second)  # a partner, run in between
        after = backbone(ones(first), first)
        backbone.train()  # GroupNorm keeps no running statistics: train == eval
        trained = backbone(ones(first), first)
    for a, b, c in zip(alone, after, trained, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(a, c, rtol=0, atol=0)


def test_features_follow_the_geometry_only(pyramids):
    """Features depend on point offsets only: a translation changes nothing, a deformation does."""
    pyramid = pyramids[0]
    backbone = small_backbone()
    shift = torch.tensor([2.0, -1.0, 0.5])
    shifted = PyramidTensors(
        [p + shift for p in pyramid.points],
        pyramid.neighbors,
        pyramid.subsampling,
        pyramid.upsampling,
    )
    squashed = PyramidTensors(
        [p * torch.tensor([1.0, 1.0, 0.7]) for p in pyramid.points],
        pyramid.neighbors,
        pyramid.subsampling,
        pyramid.upsampling,
    )
    with torch.no_grad():
        feats_c, feats_f = backbone(ones(pyramid), pyramid)
        shifted_c, shifted_f = backbone(ones(pyramid), shifted)
        squashed_c, _ = backbone(ones(pyramid), squashed)
    torch.testing.assert_close(shifted_c, feats_c, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(shifted_f, feats_f, rtol=1e-3, atol=1e-3)
    assert (squashed_c - feats_c).abs().max() > 1e-2


def test_gradients_reach_every_parameter(pyramids):
    pyramid = pyramids[0]
    backbone = small_backbone().train()
    feats_c, feats_f = backbone(ones(pyramid), pyramid)
    generator = torch.Generator().manual_seed(0)
    loss = (feats_c * torch.randn(feats_c.shape, generator=generator)).sum()
    loss = loss + (feats_f * torch.randn(feats_f.shape, generator=generator)).sum()
    loss.backward()
    for name, parameter in backbone.named_parameters():
        assert parameter.grad is not None, name
        assert torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


@pytest.mark.parametrize("fine_stage", [0, 1], ids=["fine0", "fine1-prunes-upsampling_0"])
def test_onnx_export_matches_torch_on_another_cloud_size(pyramids, tmp_path, fine_stage):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    traced, other = pyramids
    assert traced.lengths() != other.lengths()
    config = BackboneConfig(
        init_dim=8,
        stage_widths=(16, 32, 64),
        output_dim_f=16,
        group_norm_groups=4,
        fine_stage=fine_stage,
    )
    model = FlatInputKPConvFPN(small_backbone(config)).eval()
    path = tmp_path / "backbone.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            model,
            model.flat_inputs(ones(traced), traced),
            str(path),
            dynamo=False,
            input_names=model.input_names(),
            output_names=model.output_names(),
            dynamic_axes=model.dynamic_axes(),
            opset_version=17,
        )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == model.input_names()
    inputs = model.flat_inputs(ones(other), other)
    feed = {name: tensor.numpy() for name, tensor in zip(model.input_names(), inputs, strict=True)}
    onnx_c, onnx_f = session.run(model.output_names(), feed)
    with torch.no_grad():
        torch_c, torch_f = model(*inputs)
        direct_c, direct_f = model.backbone(ones(other), other)
    torch.testing.assert_close(torch_c, direct_c, rtol=0, atol=0)
    torch.testing.assert_close(torch_f, direct_f, rtol=0, atol=0)
    assert onnx_c.shape == tuple(torch_c.shape) and onnx_f.shape == tuple(torch_f.shape)
    np.testing.assert_allclose(onnx_c, torch_c.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(onnx_f, torch_f.numpy(), atol=1e-4, rtol=0)
