import numpy as np
import pytest
from scipy.spatial import cKDTree

from amr.geometry import (
    Correspondences,
    LGRConfig,
    apply,
    compute_anchors,
    extract_patch_correspondences,
    grid_subsample,
    local_to_global_registration,
    overlap_ratio,
    point_to_node_partition,
    random_transform,
    relative_rotation_error,
    relative_translation_error,
    weighted_kabsch,
    weighted_kabsch_batch,
)
from amr.geometry.transforms import make_transform


def test_kabsch_recovers_a_random_transform_exactly(rng):
    for _ in range(20):
        gt = random_transform(rng, 180, 5.0)
        src = rng.normal(size=(50, 3))
        est = weighted_kabsch(src, apply(gt, src))
        assert np.allclose(est, gt, atol=1e-9)
        assert np.isclose(np.linalg.det(est[:3, :3]), 1.0)


def test_kabsch_within_noise_from_noisy_correspondences(rng):
    gt = random_transform(rng, 180, 2.0)
    src = rng.uniform(-1, 1, size=(2000, 3))
    noise = 0.01
    tgt = apply(gt, src) + rng.normal(scale=noise, size=src.shape)
    est = weighted_kabsch(src, tgt)
    # error shrinks like noise / sqrt(N): far below the noise level itself
    assert relative_rotation_error(est, gt) < 0.1
    assert relative_translation_error(est, gt) < noise / 4


def test_kabsch_weights_ignore_zero_weighted_outliers(rng):
    gt = random_transform(rng)
    src = rng.normal(size=(40, 3))
    tgt = apply(gt, src)
    tgt[:10] = rng.normal(size=(10, 3)) * 10  # outliers
    weights = np.r_[np.zeros(10), np.ones(30)]
    assert np.allclose(weighted_kabsch(src, tgt, weights), gt, atol=1e-9)


def test_kabsch_guards_against_reflections(rng):
    src = rng.normal(size=(30, 3))
    mirrored = src * [1, 1, -1]  # the best orthogonal fit is a reflection
    est = weighted_kabsch(src, mirrored)
    assert np.isclose(np.linalg.det(est[:3, :3]), 1.0)


def test_kabsch_batch_matches_single(rng):
    gts = np.stack([random_transform(rng) for _ in range(5)])
    src = rng.normal(size=(5, 20, 3))
    tgt = np.einsum("bij,bnj->bni", gts[:, :3, :3], src) + gts[:, None, :3, 3]
    assert np.allclose(weighted_kabsch_batch(src, tgt), gts, atol=1e-9)
    with pytest.raises(ValueError):
        weighted_kabsch(src[0, :2], tgt[0, :2])


def make_patch_correspondences(rng, gt, num_patches, per_patch, outlier_share, noise=0.005):
    """Correspondences grouped in patches; a share of the patches are pure outliers."""
    src = rng.uniform(-2, 2, (num_patches, 1, 3)) + rng.normal(scale=0.1, size=(num_patches, per_patch, 3))
    tgt = apply(gt, src.reshape(-1, 3)).reshape(src.shape) + rng.normal(scale=noise, size=src.shape)
    outlier_patches = rng.random(num_patches) < outlier_share
    tgt[outlier_patches] = rng.uniform(-4, 4, (outlier_patches.sum(), 1, 3)) + rng.normal(
        scale=0.1, size=(outlier_patches.sum(), per_patch, 3)
    )
    patch_ids = np.repeat(np.arange(num_patches), per_patch)
    return Correspondences(src.reshape(-1, 3), tgt.reshape(-1, 3), np.ones(len(patch_ids)), patch_ids), outlier_patches


def test_lgr_recovers_the_transform_with_70_percent_outliers(rng):
    gt = random_transform(rng, 180, 2.0)
    correspondences, outlier_patches = make_patch_correspondences(rng, gt, 100, 8, 0.7)
    assert 0.6 < outlier_patches.mean() < 0.8
    result = local_to_global_registration(correspondences, LGRConfig(acceptance_radius=0.05))
    assert result is not None
    assert relative_rotation_error(result.transform, gt) < 0.5
    assert relative_translation_error(result.transform, gt) < 0.01
    # the inliers found are the inlier patches' correspondences
    assert abs(result.inlier_ratio - (1 - outlier_patches.mean())) < 0.05


def test_lgr_down_weights_low_score_outliers_inside_patches(rng):
    # Fine matching gives scattered wrong matches low confidence; the weighted
    # hypotheses must follow the scores rather than the raw counts.
    gt = random_transform(rng, 180, 2.0)
    correspondences, _ = make_patch_correspondences(rng, gt, 60, 10, 0.0)
    corrupt = rng.random(len(correspondences)) < 0.7
    tgt = correspondences.tgt_points.copy()
    tgt[corrupt] = rng.uniform(-4, 4, (corrupt.sum(), 3))
    scores = np.where(corrupt, 1e-4, 1.0)
    noisy = Correspondences(correspondences.src_points, tgt, scores, correspondences.patch_ids)
    result = local_to_global_registration(noisy, LGRConfig(acceptance_radius=0.05))
    assert relative_rotation_error(result.transform, gt) < 1.0
    assert relative_translation_error(result.transform, gt) < 0.02
    uniform = Correspondences(correspondences.src_points, tgt, np.ones(len(tgt)), correspondences.patch_ids)
    worse = local_to_global_registration(uniform, LGRConfig(acceptance_radius=0.05))
    assert worse.num_inliers < result.num_inliers


def test_lgr_returns_none_without_enough_matches(rng):
    correspondences = Correspondences(rng.normal(size=(4, 3)), rng.normal(size=(4, 3)), np.ones(4), np.arange(4))
    assert local_to_global_registration(correspondences) is None


def test_extract_patch_correspondences_is_mutual_top_k(rng):
    num_patches, k = 3, 6
    scores = rng.random((num_patches, k, k)) * 0.01
    perm = np.stack([rng.permutation(k) for _ in range(num_patches)])
    for p in range(num_patches):
        scores[p, np.arange(k), perm[p]] = 0.9  # one strong mutual match per row
    src_pts = rng.normal(size=(num_patches, k, 3))
    tgt_pts = rng.normal(size=(num_patches, k, 3))
    masks = np.ones((num_patches, k), dtype=bool)
    masks[0, -1] = False  # a padded point never matches
    corr = extract_patch_correspondences(scores, src_pts, tgt_pts, masks, np.ones_like(masks),
                                         LGRConfig(mutual_top_k=1, score_threshold=0.05))
    assert len(corr) == num_patches * k - 1
    assert np.all(corr.scores == 0.9)
    for p in range(num_patches):
        rows = corr.src_points[corr.patch_ids == p]
        assert len(rows) == (k - 1 if p == 0 else k)


def test_anchors_cover_the_overlap_under_gt_and_shrink_under_a_bad_transform(scene, rng):
    points = grid_subsample(scene, 0.025)
    # two crops of one scene that overlap in a band, expressed in their own frames
    src_world = points[points[:, 0] < 2.0]
    tgt_world = points[points[:, 0] > 1.0]
    gt = random_transform(rng, 180, 1.0)  # source frame -> target frame
    src = src_world  # source frame = world
    tgt = apply(gt, tgt_world)
    src_nodes, tgt_nodes = grid_subsample(src, 0.2), grid_subsample(tgt, 0.2)
    src_patches = point_to_node_partition(src, src_nodes, 64)
    tgt_patches = point_to_node_partition(tgt, tgt_nodes, 64)
    src_anchor, tgt_anchor = compute_anchors(src, tgt, src_patches, tgt_patches, gt, radius=0.0375)
    # every node in the true overlap band (x in (1, 2)) is an anchor, nodes far from it are not
    inside = (src_nodes[:, 0] > 1.1) & (src_nodes[:, 0] < 1.9)
    far = src_nodes[:, 0] < 0.7
    assert src_anchor[inside].all() and not src_anchor[far].any()
    tgt_nodes_world = apply(np.linalg.inv(gt), tgt_nodes)
    assert tgt_anchor[(tgt_nodes_world[:, 0] > 1.1) & (tgt_nodes_world[:, 0] < 1.9)].all()
    assert not tgt_anchor[tgt_nodes_world[:, 0] > 2.3].any()
    bad = gt @ make_transform(random_transform(rng, 40)[:3, :3], [0.5, 0.3, 0.0])
    bad_src, bad_tgt = compute_anchors(src, tgt, src_patches, tgt_patches, bad, radius=0.0375)
    assert bad_src.sum() < 0.6 * src_anchor.sum() and bad_tgt.sum() < 0.6 * tgt_anchor.sum()
    assert src_anchor.shape == (len(src_nodes),) and src_anchor.dtype == bool


def test_overlap_ratio(rng, scene):
    points = grid_subsample(scene, 0.025)
    half = points[points[:, 0] < 1.5]
    gt = random_transform(rng)
    moved = apply(gt, points)
    ratio = overlap_ratio(half, moved, gt, radius=0.01)
    assert ratio == 1.0  # every point of the half has its twin
    assert overlap_ratio(points, apply(gt, half), gt, 0.01) == pytest.approx(len(half) / len(points))
    assert overlap_ratio(half, moved, np.eye(4), 0.01) < 0.2
    tree = cKDTree(moved)
    assert overlap_ratio(half, moved, gt, 0.01, tgt_tree=tree) == ratio


def test_node_correspondences_match_a_brute_force_count(rng, scene):
    from amr.geometry.supervision import node_correspondences

    points = grid_subsample(scene, 0.05)
    src = points[points[:, 0] < 2.0]
    tgt_world = points[points[:, 0] > 1.2]
    gt = random_transform(rng, 180, 1.0)
    tgt = apply(gt, tgt_world)
    src_nodes, tgt_nodes = grid_subsample(src, 0.3), grid_subsample(tgt, 0.3)
    src_patches = point_to_node_partition(src, src_nodes, 16)
    tgt_patches = point_to_node_partition(tgt, tgt_nodes, 16)
    corr = node_correspondences(src, tgt, src_patches, tgt_patches, gt, radius=0.06)
    assert len(corr) > 0 and np.all(corr.overlaps > 0) and np.all(corr.overlaps <= 1)
    moved = apply(gt, src)
    dist = np.linalg.norm(moved[:, None] - tgt[None], axis=-1)
    for (s, t), overlap in zip(corr.indices[:20], corr.overlaps[:20], strict=True):
        sp = src_patches.node_knn_indices[s][src_patches.node_knn_masks[s]]
        tp = tgt_patches.node_knn_indices[t][tgt_patches.node_knn_masks[t]]
        close = dist[np.ix_(sp, tp)] <= 0.06
        expected = 0.5 * (close.any(axis=1).mean() + close.any(axis=0).mean())
        assert np.isclose(overlap, expected)
    # pairs far apart in the ground truth never appear
    node_dist = np.linalg.norm(apply(gt, src_nodes)[corr.indices[:, 0]] - tgt_nodes[corr.indices[:, 1]], axis=1)
    assert node_dist.max() < 2 * 0.3 * np.sqrt(3) + 0.06
    # under a wrong transform the count collapses
    wrong = node_correspondences(src, tgt, src_patches, tgt_patches, np.eye(4), radius=0.06)
    assert len(wrong) < len(corr) / 3


def test_anchors_take_points_within_the_radius_and_not_beyond():
    from amr.geometry import compute_anchors, point_to_node_partition

    radius = 0.0375
    src = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    # target points 0.9 r from the first source point, 1.1 r from the second, none near the third
    tgt = np.array([[0.0, 0.9 * radius, 0.0], [1.0, 1.1 * radius, 0.0], [5.0, 5.0, 5.0]])
    src_patches = point_to_node_partition(src, src, 1)
    tgt_patches = point_to_node_partition(tgt, tgt, 1)
    src_mask, tgt_mask = compute_anchors(src, tgt, src_patches, tgt_patches, np.eye(4), radius)
    assert src_mask.tolist() == [True, False, False]
    assert tgt_mask.tolist() == [True, False, False]


def test_lgr_keeps_distinct_runners_up_in_order_of_support(rng):
    # A symmetric scene in miniature: most patches agree on a wrong pose, fewer on the right
    # one, a few on a third; the runners-up are the other two poses, each once, best first.
    poses = [random_transform(rng, 180, 2.0) for _ in range(3)]
    groups = [make_patch_correspondences(rng, pose, count, 8, 0.0)[0] for pose, count in zip(poses, (30, 20, 10), strict=True)]
    offsets = np.cumsum([0] + [len(np.unique(g.patch_ids)) for g in groups[:-1]])
    merged = Correspondences(np.concatenate([g.src_points for g in groups]),
                             np.concatenate([g.tgt_points for g in groups]),
                             np.concatenate([g.scores for g in groups]),
                             np.concatenate([g.patch_ids + o for g, o in zip(groups, offsets, strict=True)]))
    config = LGRConfig(acceptance_radius=0.05)
    plain = local_to_global_registration(merged, config)
    result = local_to_global_registration(merged, config, alternatives=3)
    assert plain.alternatives == ()
    assert np.array_equal(result.transform, plain.transform)  # the winner is not touched
    assert relative_rotation_error(result.transform, poses[0]) < 0.5
    assert len(result.alternatives) == 2  # only two other poses exist: no near-duplicate of one
    for alternative, pose, patches in zip(result.alternatives, poses[1:], (20, 10), strict=True):
        assert relative_rotation_error(alternative.transform, pose) < 0.5
        assert relative_translation_error(alternative.transform, pose) < 0.01
        assert alternative.num_inliers == pytest.approx(patches * 8, abs=4)
        assert alternative.inlier_ratio == pytest.approx(alternative.num_inliers / len(merged))


def test_inlier_masks_by_the_expanded_product_match_moving_every_point():
    from amr.geometry.lgr import inlier_masks

    rng = np.random.default_rng(7)
    src = rng.uniform(-4.0, 4.0, (3000, 3))
    transforms = []
    for _ in range(40):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        rotation = q * np.sign(np.diag(r))
        rotation *= np.linalg.det(rotation)  # proper
        transforms.append(make_transform(rotation, rng.normal(0.0, 2.0, 3)))
    transforms = np.stack(transforms)
    tgt = src @ transforms[0, :3, :3].T + transforms[0, :3, 3] + rng.normal(0.0, 0.04, src.shape)
    moved = np.einsum("hij,cj->hci", transforms[:, :3, :3], src) + transforms[:, None, :3, 3]
    distances = np.linalg.norm(moved - tgt[None], axis=-1)
    masks = inlier_masks(transforms, src, tgt, 0.1)
    assert masks.shape == (40, 3000) and masks[0].mean() > 0.5
    decided = np.abs(distances - 0.1) > 1e-9  # away from the radius itself both ways agree
    assert np.array_equal(masks[decided], (distances < 0.1)[decided])
