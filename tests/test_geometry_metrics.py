import numpy as np

from amr.geometry import (
    KITTI_RRE_RTE,
    THREEDMATCH_RMSE,
    THREEDMATCH_RRE_RTE,
    apply,
    feature_match_recall,
    inlier_ratio,
    make_transform,
    random_transform,
    registration_recall,
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
)


def test_errors_of_a_known_offset(rng):
    gt = random_transform(rng)
    offset = make_transform(np.eye(3), [0.3, 0.0, 0.4])
    est = offset @ gt
    assert np.isclose(relative_rotation_error(est, gt), 0.0, atol=1e-6)
    assert np.isclose(relative_translation_error(est, gt), 0.5)
    src = rng.normal(size=(100, 3))
    assert np.isclose(registration_rmse(src, est, gt), 0.5)  # a pure shift moves every point by 0.5
    assert registration_rmse(src, gt, gt) == 0.0


def test_threshold_families():
    assert THREEDMATCH_RMSE.success(0.19, 90.0, 9.0)
    assert not THREEDMATCH_RMSE.success(0.21, 0.0, 0.0)
    assert THREEDMATCH_RRE_RTE.success(1.0, 14.9, 0.29) is True
    assert not THREEDMATCH_RRE_RTE.success(0.0, 15.1, 0.0)
    assert KITTI_RRE_RTE.success(np.nan, 4.9, 1.9)
    assert not KITTI_RRE_RTE.success(0.0, np.nan, 0.0)  # a failed estimate is never a success
    scaled = THREEDMATCH_RRE_RTE.scaled(0.1)
    assert scaled.max_rte == 0.03 and scaled.max_rre_deg == 15.0


def test_recall_inlier_ratio_and_fmr(rng):
    assert registration_recall(np.array([True, False, True, True])) == 0.75
    assert np.isnan(registration_recall(np.array([], dtype=bool)))
    gt = random_transform(rng)
    src = rng.normal(size=(100, 3))
    tgt = apply(gt, src)
    tgt[:30] += 1.0
    assert inlier_ratio(src, tgt, gt, radius=0.1) == 0.7
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), gt) == 0.0
    assert feature_match_recall(np.array([0.01, 0.06, 0.5, 0.04])) == 0.5
