"""Classical baselines (service/baselines): FPFH + RANSAC / FGR, ICP / VGICP refinement.

Synthetic scene at voxel 8 cm plus, when the shared data is present, one real bunny pair.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from conftest import SHARED_DATA

from amr.baselines import (
    GICP_AVAILABLE,
    ClassicalConfig,
    ClassicalPipeline,
    Features,
    fgr,
    fpfh_ransac,
    gicp_refine,
    icp_refine,
    preprocess,
    register_classical,
)
from amr.geometry.metrics import relative_rotation_error, relative_translation_error
from amr.geometry.transforms import apply, compose, invert, make_transform, random_rotation

VOXEL = 0.08
BUNNY = SHARED_DATA / "stanford_bunny_scans"


# --------------------------------------------------------------------------- synthetic scene


def _box_surface(rng, lo, size, density):
    """Points on the 5 visible faces (no bottom) of an axis-aligned box."""
    lo, size = np.asarray(lo, float), np.asarray(size, float)
    faces = []
    for axis in range(3):
        for side in (0.0, 1.0):
            if axis == 2 and side == 0.0:
                continue
            u, v = [a for a in range(3) if a != axis]
            n = max(int(density * size[u] * size[v]), 4)
            face = np.empty((n, 3))
            face[:, axis] = lo[axis] + side * size[axis]
            face[:, u] = lo[u] + rng.uniform(0, size[u], n)
            face[:, v] = lo[v] + rng.uniform(0, size[v], n)
            faces.append(face)
    return np.concatenate(faces)


def _sphere_cap(rng, centre, radius, density):
    n = int(density * 4 * np.pi * radius**2)
    direction = rng.normal(size=(n, 3))
    points = direction / np.linalg.norm(direction, axis=1, keepdims=True) * radius + centre
    return points[points[:, 2] > 0]


def _cylinder(rng, centre_xy, radius, height, density):
    n = int(density * 2 * np.pi * radius * height)
    angle = rng.uniform(0, 2 * np.pi, n)
    return np.c_[
        centre_xy[0] + radius * np.cos(angle),
        centre_xy[1] + radius * np.sin(angle),
        rng.uniform(0, height, n),
    ]


def _plane(rng, origin, u, v, density):
    """Points on the parallelogram origin + a u + b v, a, b in [0, 1]."""
    origin, u, v = (np.asarray(x, float) for x in (origin, u, v))
    n = int(density * np.linalg.norm(np.cross(u, v)))
    a, b = rng.uniform(0, 1, (2, n, 1))
    return origin + a * u + b * v


def _scene(rng: np.random.Generator, density: float = 1500.0, noise: float = 0.003) -> np.ndarray:
    """A room corner with clutter: floor, two walls, boxes, a ramp, spheres, cylinders; (N, 3) metres.

    Not symmetric. Geometry is fixed; rng only draws the sample positions and the
    noise, so two calls give two independent scans of the same scene (~10 points per
    8 cm voxel).
    """
    parts = [
        _plane(rng, (0, 0, 0), (4, 0, 0), (0, 3, 0), density),  # floor
        _plane(rng, (0, 0, 0), (0, 3, 0), (0, 0, 1.5), density),  # wall x = 0
        _plane(rng, (0, 0, 0), (4, 0, 0), (0, 0, 1.5), density),  # wall y = 0
        _plane(rng, (2.6, 2.0, 0), (0.8, 0, 0), (0, 0.6, 0.45), density),  # ramp
    ]
    boxes = [
        ((0.4, 0.5, 0.0), (0.6, 0.4, 0.8)),
        ((2.2, 1.2, 0.0), (0.9, 0.5, 0.45)),
        ((1.2, 2.1, 0.0), (0.3, 0.3, 1.1)),
        ((3.1, 0.3, 0.0), (0.5, 0.9, 0.3)),
        ((2.5, 1.3, 0.45), (0.25, 0.25, 0.25)),
    ]
    parts += [_box_surface(rng, lo, size, density) for lo, size in boxes]
    parts += [
        _sphere_cap(rng, (1.6, 1.0, 0.3), 0.3, density),
        _sphere_cap(rng, (0.5, 2.4, 0.0), 0.2, density),
        _sphere_cap(rng, (3.5, 1.5, 0.3), 0.12, density),
    ]
    parts += [
        _cylinder(rng, (3.3, 2.6), 0.15, 0.9, density),
        _cylinder(rng, (0.9, 1.4), 0.08, 0.5, density),
        _cylinder(rng, (2.0, 0.4), 0.25, 0.35, density),
    ]
    points = np.concatenate(parts)
    return points + rng.normal(scale=noise, size=points.shape)


@pytest.fixture(scope="module")
def synthetic_pair():
    """Source and target: independent scans of the scene, cropped to ~70% overlap, source moved by inv(gt)."""
    rng = np.random.default_rng(7)
    tgt = _scene(rng)
    src_world = _scene(rng)
    tgt = tgt[tgt[:, 0] > 0.6]
    src_world = src_world[src_world[:, 0] < 3.4]
    gt = make_transform(random_rotation(rng, 180.0), rng.uniform(-1.0, 1.0, 3))
    src = apply(invert(gt), src_world)
    return src, tgt, gt


@pytest.fixture(scope="module")
def config() -> ClassicalConfig:
    return ClassicalConfig(voxel_size=VOXEL, num_threads=1)


@pytest.fixture(scope="module")
def features(synthetic_pair, config):
    src, tgt, _ = synthetic_pair
    return preprocess(src, config), preprocess(tgt, config)


def _errors(estimate, gt):
    return relative_rotation_error(estimate, gt), relative_translation_error(estimate, gt)


# --------------------------------------------------------------------------- tests


def test_preprocess_shapes(synthetic_pair, features, config):
    src, _, _ = synthetic_pair
    src_f, _ = features
    m = len(src_f)
    assert 100 < m < len(src)
    assert (
        src_f.points.shape == (m, 3)
        and src_f.normals.shape == (m, 3)
        and src_f.fpfh.shape == (m, 33)
    )
    assert src_f.points.dtype == np.float64 and src_f.fpfh.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(src_f.normals, axis=1), 1.0, atol=1e-6)
    assert np.all(np.isfinite(src_f.fpfh)) and src_f.fpfh.sum(axis=1).min() > 0
    assert src_f.voxel_size == config.voxel_size and src_f.num_input_points == len(src)
    # One point per occupied cell of the voxel grid (the barycentres lie inside their cells, and the
    # grid is anchored at multiples of the voxel), and as many points as the input occupies cells.
    cells = np.floor(src_f.points / config.voxel_size).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == m
    assert len(np.unique(np.floor(src / config.voxel_size).astype(np.int64), axis=0)) == m


def test_ransac_then_icp_recovers_the_transform(synthetic_pair, features, config):
    _, _, gt = synthetic_pair
    src_f, tgt_f = features
    coarse, info = fpfh_ransac(src_f, tgt_f, config)
    rre, rte = _errors(coarse, gt)
    # Coarse: within RANSAC's inlier distance, so the RTE (which grows with the distance to the origin) is loose.
    assert rre < 10.0 and rte < 0.5, (rre, rte, info)
    assert info["ransac_correspondences"] > 50 and 0 < info["ransac_fitness"] <= 1
    fine, icp_info = icp_refine(src_f, tgt_f, coarse, config)
    rre, rte = _errors(fine, gt)
    assert rre < 2.0 and rte < 2 * VOXEL, (rre, rte)
    assert icp_info["icp_fitness"] > 0.3


def test_fgr_then_icp_recovers_the_transform(synthetic_pair, features, config):
    _, _, gt = synthetic_pair
    src_f, tgt_f = features
    coarse, info = fgr(src_f, tgt_f, config)
    assert set(info) == {"fgr_fitness", "fgr_inlier_rmse", "fgr_correspondences", "time_fgr_s"}
    fine, _ = icp_refine(src_f, tgt_f, coarse, config)
    rre, rte = _errors(fine, gt)
    assert rre < 2.0 and rte < 2 * VOXEL, (rre, rte, _errors(coarse, gt))


# Point-to-point settles ~1 voxel off with a 3-voxel gate on these voxel-sampled partial scans
# (border points pull it), so it gets a 2-voxel gate; point-to-plane is the default for that reason.
@pytest.mark.parametrize(("kind", "distance"), [("point_to_plane", 3.0), ("point_to_point", 2.0)])
def test_icp_from_a_perturbed_start_converges(synthetic_pair, config, kind, distance):
    src, tgt, gt = synthetic_pair
    perturbation = make_transform(
        random_rotation(np.random.default_rng(3), 3.0), [0.12, -0.08, 0.06]
    )
    init = compose(perturbation, gt)
    assert _errors(init, gt)[1] > VOXEL
    # Raw points: icp_refine samples them (and the target's normals) itself.
    fine, info = icp_refine(
        src, tgt, init, config.replace(icp_kind=kind, icp_distance_factor=distance)
    )
    rre, rte = _errors(fine, gt)
    assert rre < 1.0 and rte < VOXEL, (rre, rte)
    assert info["icp_inlier_rmse"] < VOXEL


def test_gicp_refine_converges(synthetic_pair, features, config):
    pytest.importorskip("small_gicp")
    assert GICP_AVAILABLE
    _, _, gt = synthetic_pair
    src_f, tgt_f = features
    init = compose(
        make_transform(random_rotation(np.random.default_rng(4), 3.0), [0.1, 0.1, -0.06]), gt
    )
    assert _errors(init, gt)[1] > VOXEL
    fine, info = gicp_refine(src_f, tgt_f, init, config.replace(gicp_distance_factor=3.0))
    rre, rte = _errors(fine, gt)
    assert rre < 1.0 and rte < VOXEL, (rre, rte, info)
    assert info["gicp_converged"] in (0, 1) and info["gicp_inliers"] > 0
    json.dumps(info)


def test_gicp_missing_gives_a_clear_import_error(features, config, monkeypatch):
    monkeypatch.setitem(sys.modules, "small_gicp", None)  # makes `import small_gicp` fail
    src_f, tgt_f = features
    with pytest.raises(ImportError, match="pip install"):
        gicp_refine(src_f, tgt_f, np.eye(4), config)
    with pytest.raises(ImportError, match="small_gicp"):
        ClassicalPipeline(config, "ransac", "gicp")


def test_same_seed_repeats(features, config):
    src_f, tgt_f = features
    cheap = config.replace(ransac_max_iterations=20_000, seed=5)
    first, info_a = fpfh_ransac(src_f, tgt_f, cheap)
    second, info_b = fpfh_ransac(src_f, tgt_f, cheap)
    np.testing.assert_array_equal(first, second)
    assert info_a["ransac_correspondences"] == info_b["ransac_correspondences"]
    # (With num_threads > 1 Open3D's RANSAC threads race for the best hypothesis: not bit-repeatable.)
    np.testing.assert_array_equal(fgr(src_f, tgt_f, config)[0], fgr(src_f, tgt_f, config)[0])


def test_pipeline_info_is_small_and_json(synthetic_pair, features, config):
    src, tgt, gt = synthetic_pair
    src_f, tgt_f = features
    # Cached features: the global stage and the refinement reuse them.
    transform, info = ClassicalPipeline(config, "ransac", "icp")(src_f, tgt_f)
    rre, rte = _errors(transform, gt)
    assert rre < 2.0 and rte < 2 * VOXEL
    assert info["time_preprocess_s"] == 0.0 and info["time_total_s"] >= info["time_ransac_s"]
    assert info["num_source_points"] == len(src_f)
    assert len(info) < 30 and all(type(v) in (int, float) for v in info.values())
    json.dumps(info)
    # Raw points through the one-call form, FGR without refinement.
    transform, info = register_classical(src, tgt, config, "fgr", None)
    assert transform.shape == (4, 4) and info["time_preprocess_s"] > 0 and "icp_fitness" not in info
    json.dumps(info)


def test_bad_inputs_raise_value_error(config, features):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="at least 10"):
        preprocess(rng.normal(size=(5, 3)), config)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        preprocess(rng.normal(size=(100, 2)), config)
    bad = rng.normal(size=(100, 3))
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        preprocess(bad, config)
    with pytest.raises(
        ValueError, match="after voxel sampling"
    ):  # 100 points inside one voxel of 5 cm
        preprocess(rng.uniform(0, 0.01, (100, 3)), config)
    with pytest.raises(ValueError, match="voxel"):
        fpfh_ransac(*features, config.replace(voxel_size=0.1))
    with pytest.raises(ValueError, match="at least 10"):
        icp_refine(rng.normal(size=(4, 3)), rng.normal(size=(100, 3)), np.eye(4), config)
    with pytest.raises(ValueError, match=r"init has shape \(3, 3\), expected \(4, 4\)"):
        icp_refine(*features, np.eye(3), config)
    with pytest.raises(ValueError, match="voxel_size"):
        ClassicalConfig(voxel_size=0.0)
    with pytest.raises(ValueError, match="icp_kind"):
        ClassicalConfig(icp_kind="plane")
    with pytest.raises(ValueError, match="global_method"):
        ClassicalPipeline(config, "teaser")
    with pytest.raises(ValueError, match="refine"):
        ClassicalPipeline(config, "ransac", "ndt")


def test_config_distances_scale_with_the_voxel():
    small, large = ClassicalConfig(voxel_size=0.002), ClassicalConfig(voxel_size=0.02)
    assert large.feature_radius == pytest.approx(10 * small.feature_radius)
    assert small.ransac_distance == pytest.approx(small.ransac_distance_factor * 0.002)
    assert small.icp_distance == pytest.approx(small.icp_distance_factor * 0.002)


def test_config_from_method_options():
    from amr.evaluation.methods import MethodOptions

    options = MethodOptions(
        voxel_size=0.003, seed=9, extra={"feature_radius_factor": 7.5, "steps": 3}
    )
    config = ClassicalConfig.from_options(options)
    assert config.voxel_size == 0.003 and config.seed == 9 and config.feature_radius_factor == 7.5


@pytest.mark.skipif(not (BUNNY / "pairs.json").exists(), reason="shared real data not present")
def test_real_bunny_pair():
    spec = json.loads((BUNNY / "pairs.json").read_text())
    entry = next(p for p in spec["pairs"] if p["id"] == "bun045_to_bun000")
    src, tgt = np.load(BUNNY / entry["source"]), np.load(BUNNY / entry["target"])
    gt = np.asarray(entry["T_target_source"])
    config = ClassicalConfig(voxel_size=0.003, num_threads=1)
    src_f, tgt_f = preprocess(src, config), preprocess(tgt, config)
    assert isinstance(src_f, Features) and len(src_f) < 5000
    transform, info = ClassicalPipeline(config, "ransac", "icp")(src_f, tgt_f)
    rre, rte = _errors(transform, gt)
    assert rre < 2.0 and rte < 2 * config.voxel_size, (rre, rte, info)
