"""Rotation hypotheses, verification, calibration files and automatic scale, on the real code of a
tiny bundle (the shipped bundle's accuracy is tested in test_shipped_bundle.py)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from amr.errors import OptionsError
from amr.geometry import apply
from amr.geometry.frames import ScaledFrame, transform_to_data_units, transform_to_model_units
from amr.geometry.transforms import make_transform
from amr.runtime.bundle import BundleError, load_manifest, sha256_of, write_manifest
from amr.runtime.chain import prepare_encoding, rotate_encoded_cloud, run_chain
from amr.runtime.hypotheses import rotation_hypotheses
from amr.runtime.runtime import RegistrationOptions, Runtime
from amr.runtime.scale import ScaleError, choose_voxel
from amr.runtime.verification import (
    CHECK_FEATURES,
    FREE_SPACE_FEATURES,
    Calibration,
    CalibrationError,
    LogisticModel,
    ScaleRange,
    cloud_normals,
    cloud_viewpoint,
    encoded_free_space,
    free_space_checks,
    geometric_checks,
    structure_checks,
    surface_variation,
)


@pytest.fixture(scope="module")
def tiny(shared_tiny_bundle):
    return shared_tiny_bundle


@pytest.fixture(scope="module")
def runtime(tiny):
    return Runtime.load(tiny.dir)


def test_a_turned_model_frame_maps_transforms_back_to_the_callers_frame(rng):
    turn = Rotation.random(random_state=3).as_matrix()
    src_frame, tgt_frame = ScaledFrame(rng.normal(size=3), 4.0, turn), ScaledFrame(rng.normal(size=3), 4.0)
    truth = make_transform(Rotation.random(random_state=4).as_matrix(), rng.normal(size=3))
    points = rng.normal(size=(20, 3))
    model = transform_to_model_units(truth, src_frame, tgt_frame)
    assert np.allclose(apply(model, src_frame.to_model(points)), tgt_frame.to_model(apply(truth, points)))
    assert np.allclose(transform_to_data_units(model, src_frame, tgt_frame), truth)


def test_rotation_hypotheses_start_unturned_and_are_the_tetrahedral_group_at_twelve():
    rotations = rotation_hypotheses(12)
    assert np.allclose(rotations[0], np.eye(3))
    group = Rotation.create_group("T").as_matrix()
    assert all(any(np.allclose(r, g, atol=1e-9) for g in group) for r in rotations)
    # well spread: the first four are pairwise at least 90 degrees apart
    first = Rotation.from_matrix(rotations[:4])
    gaps = [(first[i].inv() * first[j]).magnitude() for i in range(4) for j in range(i + 1, 4)]
    assert np.degrees(min(gaps)) >= 90.0
    assert len(rotation_hypotheses(24)) == 24
    with pytest.raises(ValueError, match="1..24"):
        rotation_hypotheses(25)


def test_a_chain_on_a_turned_encoding_reports_the_callers_frame(runtime, tiny):
    pair = tiny.pair_set.pairs[0]
    src = runtime.encode(pair.load_source(), 0.025)
    tgt = runtime.encode(pair.load_target(), 0.025)
    turn = Rotation.from_euler("xyz", [30, -50, 120], degrees=True).as_matrix()
    turned = rotate_encoded_cloud(runtime.networks, src, turn, runtime.manifest.preprocess.fine_stage)
    assert np.allclose(turned.points_f, src.points_f @ turn.T, atol=1e-5)
    assert not np.allclose(turned.feats_f, src.feats_f)  # the backbone ran again, in the turned frame
    chain = run_chain(runtime.networks, runtime.manifest.chain, turned, tgt, (), pair.T_target_source)
    assert np.allclose(chain.transform, pair.T_target_source, atol=1e-9)
    # under the truth, the checks see the same overlap from the turned encoding as from the plain one
    plain = geometric_checks(src, tgt, transform_to_model_units(pair.T_target_source, src.frame, tgt.frame), 0.0375)
    turned_checks = geometric_checks(turned, tgt, transform_to_model_units(pair.T_target_source, turned.frame,
                                                                           tgt.frame), 0.0375)
    assert turned_checks["overlap_src"] == pytest.approx(plain["overlap_src"], abs=1e-6)
    assert plain["overlap_src"] > 0.3 and plain["normal_agreement"] > 0.8


def test_the_normals_read_the_pyramids_neighbours_as_a_fresh_search_would(runtime, tiny):
    from amr.geometry.normals import pca_normals

    pair = tiny.pair_set.pairs[0]
    cloud = runtime.encode(pair.load_source(), 0.025)  # encoding makes the normals (its cache)
    _, nearest = cloud.tree.query(cloud.points_f, k=10)
    assert np.array_equal(cloud_normals(cloud), pca_normals(cloud.points_f, nearest))
    turned = rotate_encoded_cloud(runtime.networks, cloud, Rotation.from_euler("z", 90, degrees=True).as_matrix(),
                                  runtime.manifest.preprocess.fine_stage)
    _, nearest = turned.tree.query(turned.points_f, k=10)
    assert np.array_equal(cloud_normals(turned), pca_normals(turned.points_f, nearest))


def test_the_checks_tell_the_truth_from_a_flip(runtime, tiny):
    pair = tiny.pair_set.pairs[0]
    src = runtime.encode(pair.load_source(), 0.025)
    tgt = runtime.encode(pair.load_target(), 0.025)
    right = transform_to_model_units(pair.T_target_source, src.frame, tgt.frame)
    flipped = right @ make_transform(Rotation.from_euler("z", 180, degrees=True).as_matrix(), np.zeros(3))
    good, bad = geometric_checks(src, tgt, right, 0.0375), geometric_checks(src, tgt, flipped, 0.0375)
    assert good["overlap_src"] > 2 * bad["overlap_src"]
    assert good["residual"] < bad["residual"] or bad["overlap_src"] == 0.0
    # both directions at once give the same figures as one after the other
    assert geometric_checks(src, tgt, right, 0.0375, workers=2) == good
    assert geometric_checks(src, tgt, flipped, 0.0375, workers=2) == bad


def test_free_space_tells_a_symmetric_flip_that_fits_the_surfaces_from_the_truth(runtime):
    """The synthetic room pair of examples/ (fragments in their sensors' frames): turned by 180
    degrees about the vertical through its centre, a room still lays walls on walls, but puts
    the source where the target's camera saw empty space."""
    from conftest import REPO_ROOT

    room = REPO_ROOT / "examples" / "synth_room"
    src = runtime.encode(np.load(room / "source.npy"), 0.025)
    tgt = runtime.encode(np.load(room / "target.npy"), 0.025)
    right = transform_to_model_units(np.loadtxt(room / "T_target_source.txt"), src.frame, tgt.frame)
    centre = src.points_f.mean(axis=0)
    turn = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    flipped = right @ make_transform(turn, centre - turn @ centre)
    good, bad = encoded_free_space(src, tgt, right), encoded_free_space(src, tgt, flipped)
    violations = ("free_space_src", "free_space_tgt")
    # a fragment fuses frames from several camera poses, its origin is only the first: the
    # truth shows a few violations (0.10 and 0.04 here), the flip many (0.34 and 0.40)
    assert max(good[k] for k in violations) < 0.15, good
    assert min(bad[k] for k in violations) > 3 * max(good[k] for k in violations), (good, bad)
    # the overlapping part of each cloud falls where the other's camera saw a surface
    assert min(good["seen_src"], good["seen_tgt"]) > 0.2, good


def test_the_common_views_structure_tells_a_symmetric_turn_from_the_truth(runtime):
    """The synthetic room pair turned by 180 degrees about the vertical: walls and floor still meet
    walls and floor, but the furniture of one cloud meets nothing off a plane in the other. The
    figures need no backbone: the clouds prepared alone give the same ones."""
    from conftest import REPO_ROOT

    room = REPO_ROOT / "examples" / "synth_room"
    points = np.load(room / "source.npy"), np.load(room / "target.npy")
    src, tgt = (runtime.encode(p, 0.025) for p in points)
    right = transform_to_model_units(np.loadtxt(room / "T_target_source.txt"), src.frame, tgt.frame)
    centre = src.points_f.mean(axis=0)
    turn = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    flipped = right @ make_transform(turn, centre - turn @ centre)
    radius = runtime.manifest.chain.anchor_radius
    good, bad = structure_checks(src, tgt, right, radius), structure_checks(src, tgt, flipped, radius)
    # here 0.66 against 0.007, while a fifth to a quarter of either overlap lies off a plane
    assert good["structure_overlap"] > 0.4 > 0.05 > bad["structure_overlap"], (good, bad)
    assert 0.1 < good["structure_share"] < 0.5 and 0.0 < good["translation_constraint"] <= 1.0 / 3.0
    variation = surface_variation(src)
    assert variation.shape == (len(src.points_f),) and 0.0 <= variation.min() and variation.max() <= 1.0 / 3.0
    prepared = [prepare_encoding(p, runtime.manifest.preprocess, 0.025) for p in points]
    assert prepared[0].feats_f is None
    assert structure_checks(*prepared, right, radius) == good
    assert structure_checks(*prepared, flipped, radius) == bad


def _box_surface(low, high, step: float = 0.02) -> np.ndarray:
    """(N, 3) points on the faces of an axis-aligned box standing on z = low[2] (no bottom face)."""
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    faces = []
    for axis in range(3):
        u, v = (a for a in range(3) if a != axis)
        grid = np.stack(np.meshgrid(np.arange(low[u], high[u] + 1e-9, step), np.arange(low[v], high[v] + 1e-9, step)),
                        axis=-1).reshape(-1, 2)
        for side in (low[axis], high[axis]) if axis != 2 else (high[axis],):
            face = np.empty((len(grid), 3))
            face[:, [u, v]], face[:, axis] = grid, side
            faces.append(face)
    return np.concatenate(faces)


def test_a_view_that_matches_itself_under_a_turn_is_told_from_one_that_does_not(runtime, rng):
    """Two scans of a square table on a floor match themselves under a quarter turn about the
    floor's normal, so nothing in them can tell that turn from the truth; an L of two boxes does
    not. The turn's axis comes from the normals, which a cube's own spread would not give."""
    xy = np.stack(np.meshgrid(np.arange(-1.5, 1.5, 0.02), np.arange(-1.5, 1.5, 0.02)), axis=-1).reshape(-1, 2)
    floor = np.c_[xy, np.zeros(len(xy))]
    square = np.concatenate([floor, _box_surface([-0.4, -0.4, 0.0], [0.4, 0.4, 0.7])])
    ell = np.concatenate([floor, _box_surface([-0.6, -0.4, 0.0], [0.6, 0.0, 0.7]),
                          _box_surface([0.2, 0.0, 0.0], [0.6, 0.8, 0.4])])
    radius = runtime.manifest.chain.anchor_radius
    figures = {}
    for name, scene in (("square", square), ("ell", ell)):
        src, tgt = (prepare_encoding(scene + rng.normal(scale=0.002, size=scene.shape), runtime.manifest.preprocess)
                    for _ in range(2))
        figures[name] = structure_checks(src, tgt, np.eye(4), radius)
    # over eight noise draws 0.87-1.0 and 0.91-1.0 against 0.49-0.56 and 0.72-0.73 (the floor still
    # meets the floor under the turn); the voxel grid and the noise keep the square short of exact
    assert figures["square"]["symmetric_structure"] > 0.8 > 0.65 > figures["ell"]["symmetric_structure"], figures
    assert figures["square"]["symmetric_overlap"] > 0.85 > 0.8 > figures["ell"]["symmetric_overlap"], figures
    assert min(f["structure_overlap"] for f in figures.values()) > 0.9  # both aligned as they are


def test_a_cloud_whose_origin_is_far_away_or_not_its_sensor_has_no_viewpoint(rng):
    directions = rng.normal(size=(40000, 3))
    points = 2.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True)  # a room seen from its centre
    assert cloud_viewpoint(points, np.zeros(3)) is not None
    assert cloud_viewpoint(points + [4000.0, 0.0, 0.0], np.zeros(3)) is None  # georeferenced
    # moved off its sensor (turned about a far corner, say): from the origin, the near side of the
    # shell hides the far side, which no sensor there would have seen
    assert cloud_viewpoint(points + [3.0, 0.0, 0.0], np.zeros(3)) is None
    assert free_space_checks(points + [4000.0, 0.0, 0.0], np.zeros(3), points, np.zeros(3), np.eye(4)) is None
    checks = free_space_checks(points, np.zeros(3), points, np.zeros(3), np.eye(4))
    assert set(checks) == set(FREE_SPACE_FEATURES) and checks["free_space_src"] == 0.0  # itself: nothing in front
    assert checks["seen_src"] == checks["seen_tgt"] == 1.0  # ... and all of it where a surface was seen
    # a dome seen from below, moved out of the other's view (below the origin): nothing is
    # violated, and the seen share says why
    dome = points[points[:, 2] > 0.5]
    aside = free_space_checks(dome, np.zeros(3), dome, np.zeros(3), make_transform(np.eye(3), [0.0, 0.0, -5.0]))
    assert aside["free_space_src"] == 0.0 and aside["seen_src"] == 0.0


def test_exhaustive_search_refines_every_hypothesis_and_the_default_refines_few(runtime, tiny):
    pair = tiny.pair_set.pairs[0]
    src, tgt = pair.load_source(), pair.load_target()
    every = runtime.register(src, tgt, RegistrationOptions(hypotheses=4, voxel_size=0.025), exhaustive=True)
    assert [c.rotation_index for c in every.search.candidates][0] == 0
    assert sorted(c.rotation_index for c in every.search.candidates) == [0, 1, 2, 3]
    assert all(c.chain is not None for c in every.search.candidates)
    few = runtime.register(src, tgt, RegistrationOptions(hypotheses=4, voxel_size=0.025))
    assert sum(c.chain is not None for c in few.search.candidates) == 3  # the first + refine_top (2)
    # without a calibration the most inliers win, and nothing claims to be registered
    chosen = few.search.best
    assert chosen.num_inliers == max(c.num_inliers for c in few.search.candidates if c.chain is not None)
    assert few.registered is None and few.confidence is None
    one = runtime.register(src, tgt, RegistrationOptions(hypotheses=1, voxel_size=0.025))
    assert len(one.search.candidates) == 1


def test_runners_up_are_screened_in_every_frame_and_refined_like_the_winners(runtime, tiny):
    """alternatives=2: each frame's base LGR gives up to two distinct runners-up, the first
    chain's own included; each is screened at its own transform (its own inliers), and refining
    one resumes it with the step models like a frame's winner. Without them the search is the
    one it was, bit for bit."""
    from amr.geometry import rotation_error_deg

    pair = tiny.pair_set.pairs[0]
    src, tgt = pair.load_source(), pair.load_target()
    options = RegistrationOptions(hypotheses=4, voxel_size=0.025)
    plain = runtime.register(src, tgt, options, exhaustive=True)
    again = runtime.register(src, tgt, options, exhaustive=True, alternatives=0)
    assert [c.chain.transform.tolist() for c in again.search.candidates] == \
        [c.chain.transform.tolist() for c in plain.search.candidates]
    wide = runtime.register(src, tgt, options, exhaustive=True, alternatives=2)
    runners = [c for c in wide.search.candidates if c.alternative]
    assert {c.rotation_index for c in runners} <= {0, 1, 2, 3} and 0 in {c.rotation_index for c in runners}
    assert all(c.alternative in (1, 2) for c in runners)
    assert len(wide.search.candidates) == len(plain.search.candidates) + len(runners)
    # the first chain and each frame's winner are what they were without runners-up
    winners = {c.rotation_index: c for c in wide.search.candidates if not c.alternative}
    for c in plain.search.candidates:
        assert np.array_equal(winners[c.rotation_index].chain.transform, c.chain.transform)
    for frame in {c.rotation_index for c in runners}:
        poses = [winners[frame].screen_transform if frame else wide.search.candidates[0].chain.steps[0].transform]
        poses += [c.screen_transform for c in sorted(runners, key=lambda c: c.alternative) if c.rotation_index == frame]
        for i, a in enumerate(poses):  # distinct from the winner and from each other
            for b in poses[i + 1:]:
                assert (rotation_error_deg(a[:3, :3], b[:3, :3]) > 10.0
                        or np.linalg.norm(a[:3, 3] - b[:3, 3]) > 0.5)  # data = model units at 2.5 cm
    for c in runners:
        assert c.chain is not None and c.chain.steps[0].model == 0
        assert np.array_equal(c.chain.steps[0].transform, c.screen_transform)
        assert c.chain.steps[0].num_inliers == c.screen_inliers
        assert len(c.chain.steps) > 1 and all(s.model for s in c.chain.steps[1:])
    assert wide.search.summary()["candidates"][-1]["alternative"] in (0, 1, 2)
    one = runtime.register(src, tgt, RegistrationOptions(hypotheses=1, voxel_size=0.025), alternatives=2)
    assert len(one.search.candidates) == 1  # a single chain screens nothing


def _calibration(**changes) -> Calibration:
    model = LogisticModel(CHECK_FEATURES, (0.0,) * len(CHECK_FEATURES), (1.0,) * len(CHECK_FEATURES),
                          (0.0,) * (len(CHECK_FEATURES) - 1) + (1.0,), 0.0)
    calibration = Calibration(model, 0.6, 0.9, screen=model, scale_range=ScaleRange(60.0, 300.0, 800.0),
                              search={"hypotheses": 4, "refine_top": 1})
    return dataclasses.replace(calibration, **changes)


def test_calibration_round_trips_and_refuses_bad_files(tmp_path):
    calibration = _calibration()
    assert Calibration.from_dict(json.loads(json.dumps(calibration.to_dict()))) == calibration
    features = dict.fromkeys(CHECK_FEATURES, 0.0)
    assert calibration.confidence({**features, "feature_agreement": 3.0}) > calibration.confidence(features)
    # the flag, when there is one, is what callers see; the verdict still ranks the candidates
    flag = dataclasses.replace(calibration.verdict, bias=-5.0)
    flagged = dataclasses.replace(calibration, flag=flag)
    assert flagged.confidence(features) < calibration.confidence(features)
    assert flagged.candidate_score(features) == calibration.candidate_score(features)
    assert Calibration.from_dict(json.loads(json.dumps(flagged.to_dict()))) == flagged
    # the free-space flag answers when the features have the free-space checks, with its own threshold
    names = CHECK_FEATURES + FREE_SPACE_FEATURES
    free_flag = LogisticModel(names, (0.0,) * len(names), (1.0,) * len(names),
                             (0.0,) * (len(names) - 3) + (-4.0, 0.0, 0.0), 2.0)  # on free_space_tgt
    both = dataclasses.replace(flagged, flag_free_space=free_flag, registered_threshold_free_space=0.8)
    assert both.confidence(features) == flagged.confidence(features)  # no viewpoint: the flag without free space
    seen = {"seen_src": 0.5, "seen_tgt": 0.5}
    clean, violated = {**features, **seen, "free_space_src": 0.0, "free_space_tgt": 0.0}, \
        {**features, **seen, "free_space_src": 0.0, "free_space_tgt": 0.5}
    assert both.confidence(clean) == free_flag.probability(clean) > 0.8
    assert both.registered(clean) == (free_flag.probability(clean), True)
    assert both.registered(violated)[1] is False
    assert Calibration.from_dict(json.loads(json.dumps(both.to_dict()))) == both
    # so does the free-space verdict, for the candidates' scores
    free_verdict = LogisticModel(names, (0.0,) * len(names), (1.0,) * len(names), (0.0,) * (len(names) - 3) + (-4.0, 0.0, 0.0), 2.0)
    judged = dataclasses.replace(both, verdict_free_space=free_verdict)
    assert judged.candidate_score(features) == both.candidate_score(features) and both.uses_free_space
    assert judged.candidate_score(clean) > 0.8 > judged.candidate_score(violated)
    assert Calibration.from_dict(json.loads(json.dumps(judged.to_dict()))) == judged
    screened = dataclasses.replace(judged, screen_free_space=free_verdict)
    assert screened.screen_score(features) == calibration.screen.probability(features)
    assert screened.screen_score(clean) == free_verdict.probability(clean)
    assert Calibration.from_dict(json.loads(json.dumps(screened.to_dict()))) == screened
    with pytest.raises(CalibrationError, match="unknown verification features"):
        LogisticModel(("magic",), (0.0,), (1.0,), (1.0,), 0.0)
    broken = calibration.to_dict()
    broken["verdict"]["scale"][0] = 0.0
    with pytest.raises(CalibrationError, match="positive"):
        Calibration.from_dict(broken)
    with pytest.raises(CalibrationError, match="format"):
        Calibration.from_dict({**calibration.to_dict(), "format": 99})


def _calibrated_bundle(tiny, directory, calibration: Calibration):
    """A copy of the tiny bundle in directory with the calibration installed."""
    import shutil

    shutil.copytree(tiny.dir, directory)
    (directory / "calibration.json").write_text(json.dumps(calibration.to_dict()))
    manifest = load_manifest(directory)
    files = {**manifest.files, "calibration.json": sha256_of(directory / "calibration.json")}
    write_manifest(directory, dataclasses.replace(manifest, files=files, calibration="calibration.json"))
    return directory


def test_a_bundle_with_a_calibration_verifies_it_and_gives_a_verdict(tiny, tmp_path):
    bundle = _calibrated_bundle(tiny, tmp_path / "calibrated", _calibration())
    runtime = Runtime.load(bundle)
    pair = tiny.pair_set.pairs[0]
    result = runtime.register(pair.load_source(), pair.load_target())
    assert result.confidence is not None and isinstance(result.registered, bool)
    assert result.registered == (result.confidence >= 0.6)
    assert len(result.search.candidates) <= 4  # the calibration's default hypotheses
    payload = result.to_dict()
    assert payload["registered"] == result.registered and payload["scale"]["strategy"].startswith("auto")
    # an edited calibration is caught like an edited graph
    (bundle / "calibration.json").write_text(json.dumps(_calibration(registered_threshold=0.0).to_dict()))
    with pytest.raises(BundleError, match="calibration.json is corrupt"):
        Runtime.load(bundle)


def test_the_calibrations_search_screens_runners_up_and_refines_the_best_of_all_priors(tiny, tmp_path):
    """A calibration whose search asks for alternatives gets them in the default search: every
    frame's runners-up screened beside its winner, the best `refine_top` of all those priors
    refined by the screening model's order, whichever frame or rank they come from."""
    calibration = _calibration(accept_threshold=1.0, search={"hypotheses": 4, "refine_top": 3, "alternatives": 2})
    runtime = Runtime.load(_calibrated_bundle(tiny, tmp_path / "calibrated", calibration))
    pair = tiny.pair_set.pairs[0]
    result = runtime.register(pair.load_source(), pair.load_target(), RegistrationOptions(voxel_size=0.025))
    candidates = result.search.candidates
    assert any(c.alternative for c in candidates) and len(candidates) > 4
    assert sum(c.chain is not None for c in candidates) == 1 + 3  # the first chain + refine_top
    screened = sorted(candidates[1:], key=lambda c: -c.screen_score)
    assert [c.chain is not None for c in screened] == [True] * 3 + [False] * (len(screened) - 3)
    for c in screened:
        assert c.screen_score == pytest.approx(calibration.screen.probability(c.screen_features))
    assert result.search.summary()["chosen_alternative"] == result.search.best.alternative


def test_free_space_models_score_every_candidate_and_prior_by_its_checks(tiny, tmp_path):
    """With a free-space verdict and screen in the calibration, the search computes the free-space
    checks of each screened prior and refined candidate in the caller's (unturned) frames,
    turned hypotheses included, and orders and ranks by those models; the returned result's
    quality carries the checks it was judged by."""
    from conftest import REPO_ROOT

    names = CHECK_FEATURES + FREE_SPACE_FEATURES
    # the tiny verdict, plus a strong penalty on the source's violations
    free_verdict = LogisticModel(names, (0.0,) * len(names), (1.0,) * len(names),
                                 (0.0,) * (len(CHECK_FEATURES) - 1) + (1.0, -20.0, 0.0, 0.0, 0.0), 0.0)
    free_screen = dataclasses.replace(free_verdict, bias=-1.0)
    calibration = _calibration(verdict_free_space=free_verdict, screen_free_space=free_screen)
    runtime = Runtime.load(_calibrated_bundle(tiny, tmp_path / "calibrated", calibration))
    room = REPO_ROOT / "examples" / "synth_room"
    src, tgt = np.load(room / "source.npy"), np.load(room / "target.npy")
    result = runtime.register(src, tgt, RegistrationOptions(hypotheses=4, voxel_size=0.025), exhaustive=True)
    refined = [c for c in result.search.candidates if c.chain is not None]
    assert len(refined) == 4
    src_e, tgt_e = runtime.encode(src, 0.025), runtime.encode(tgt, 0.025)
    for candidate in refined:
        assert set(FREE_SPACE_FEATURES) <= set(candidate.features)
        assert candidate.score == pytest.approx(free_verdict.probability(candidate.features))
        # the checks of the candidate's transform in the caller's frames, whichever frame it ran in
        expected = encoded_free_space(src_e, tgt_e, transform_to_model_units(candidate.chain.transform,
                                                                            src_e.frame, tgt_e.frame))
        assert {k: candidate.features[k] for k in FREE_SPACE_FEATURES} == pytest.approx(expected)
        if candidate.rotation_index:  # screened first, by the free-space screen
            assert set(FREE_SPACE_FEATURES) <= set(candidate.screen_features)
            assert candidate.screen_score == pytest.approx(free_screen.probability(candidate.screen_features))
    assert result.search.best.score == max(c.score for c in refined)
    assert set(FREE_SPACE_FEATURES) <= set(result.quality)


def test_automatic_scale_keeps_units_exact_fits_objects_and_refuses_what_no_scale_suits(runtime, scene):
    preprocess, cap = runtime.manifest.preprocess, 1200
    scale_range = ScaleRange(low=40.0, median=200.0, high=900.0)
    metres = choose_voxel(scene, scene[::2], preprocess, cap, scale_range, reference_voxel=0.025)
    millimetres = choose_voxel(scene * 1000, scene[::2] * 1000, preprocess, cap, scale_range, reference_voxel=0.025)
    assert metres.strategy == "auto-units" and metres.voxel_size == pytest.approx(0.025)
    assert millimetres.voxel_size == pytest.approx(25.0)
    # an outdoor model's reference voxel (0.5 m): the same room 20 times larger in metres is
    # registered at exactly that voxel, reaching the networks as the room does at 2.5 cm
    street = choose_voxel(scene * 20, scene[::2] * 20, preprocess, cap, scale_range, reference_voxel=0.5)
    assert street.strategy == "auto-units" and street.voxel_size == pytest.approx(0.5)
    assert street.superpoints == metres.superpoints
    # a 60 cm object: no power of ten of 2.5 cm gives the trained counts, so the voxel is fitted
    small = choose_voxel(scene * 0.2, scene[::2] * 0.2, preprocess, cap, scale_range, reference_voxel=0.025)
    assert small.strategy == "auto-fitted" and 0.0025 < small.voxel_size < 0.025
    assert max(small.superpoints) == pytest.approx(200, rel=0.25)
    # a given voxel too fine for the cap is coarsened until both clouds fit
    fine = choose_voxel(scene, scene, preprocess, 100, scale_range, voxel_size=0.002, reference_voxel=0.025)
    assert fine.strategy == "coarsened" and max(fine.superpoints) <= 100 and fine.voxel_size > 0.002
    sparse = np.random.default_rng(0).uniform(-1, 1, size=(30, 3))
    with pytest.raises(ScaleError, match="no scale suits"):
        choose_voxel(sparse, scene, preprocess, cap, scale_range, reference_voxel=0.025)
    with pytest.raises(ValueError, match="not both"):
        choose_voxel(scene, scene, preprocess, cap, scale_range, voxel_size=0.02, unit_scale=1.0, reference_voxel=0.025)


def test_hypotheses_option_is_checked():
    with pytest.raises(OptionsError, match="hypotheses: Input should be greater than or equal to 1"):
        RegistrationOptions(hypotheses=0)
    with pytest.raises(OptionsError, match="hypotheses: Input should be less than or equal to 24"):
        RegistrationOptions(hypotheses=25)
    with pytest.raises(OptionsError, match="not both"):
        RegistrationOptions(voxel_size=0.01, unit_scale=1.0)


def test_the_stacked_free_space_model_only_takes_evidence_away(rng):
    """bench/fit_verification.py's stacked verdict: fitted on rows whose label depends on the base
    logit and on the violation share, it weighs them the right way round, never rewards a
    candidate for violating nothing or for lying outside the other's view, and the one
    LogisticModel it writes computes exactly the stacked formula."""
    import sys

    from conftest import REPO_ROOT

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    base = _calibration().verdict  # its logit is feature_agreement
    rows = []
    for _ in range(3000):
        features = {name: float(rng.uniform(0.0, 1.0)) for name in CHECK_FEATURES + FREE_SPACE_FEATURES}
        features["feature_agreement"] = float(rng.normal(0.0, 2.0))
        # right when the base says so and little lies in the other's free space; the seen
        # share is noise here, so its fitted weight must come out at zero, never positive
        z = 2.0 * features["feature_agreement"] - 8.0 * features["free_space_src"] + 2.0
        rows.append({"features": features, "label": bool(rng.uniform() < 1.0 / (1.0 + np.exp(-z)))})
    model, held_out = fv._stacked(base, rows, "features", quiet=True, groups=[str(i % 30) for i in range(len(rows))])
    weights = dict(zip(model.features, model.weights, strict=True))
    assert weights["feature_agreement"] > 0 and weights["free_space_src"] < -4.0
    assert weights["seen_src"] <= 0 and weights["seen_tgt"] <= 0 and weights["free_space_tgt"] <= 0
    inputs = np.array(fv._stacked_inputs(base, rows[0]["features"]))
    coefficients = fv._fit_stacked(np.array([fv._stacked_inputs(base, r["features"]) for r in rows]),
                                   np.array([r["label"] for r in rows]))
    assert model.probability(rows[0]["features"]) == pytest.approx(
        1.0 / (1.0 + np.exp(-(coefficients[0] + inputs @ coefficients[1:]))), abs=1e-9)
    assert held_out.shape == (len(rows),) and np.all((held_out > 0) & (held_out < 1))


def test_the_replay_makes_only_the_candidates_the_policy_would_make():
    """bench/fit_verification.py's replay on exhaustive records: a runner-up (alternative 1) or a
    rotation beyond `hypotheses` is neither screened, refined nor counted in the oracle unless
    the policy makes it; with alternatives=1 the right runner-up is screened first and chosen."""
    import sys

    from conftest import REPO_ROOT

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    calibration = _calibration()  # verdict and screen: sigmoid(feature_agreement); accept 0.9

    def candidate(rotation, alternative, agreement, label):
        features = {name: 0.0 for name in CHECK_FEATURES} | {"feature_agreement": agreement}
        return {"rotation_index": rotation, "alternative": alternative, "features": features,
                "screen_features": features, "screen_inliers": 10, "num_inliers": 10, "label": label}

    record = {"candidates": [candidate(0, 0, 0.0, False), candidate(1, 0, 0.5, False),
                             candidate(1, 1, 1.5, True), candidate(5, 0, 3.0, True)]}
    plain, (chosen,) = fv.replay([record], calibration, 4, 2, 0.9, alternatives=0)
    assert plain["oracle_rr"] == 0.0 and plain["screens_per_pair"] == 1 and not chosen["label"]
    wide, (chosen,) = fv.replay([record], calibration, 4, 2, 0.9, alternatives=1)
    assert wide["oracle_rr"] == 1.0 and wide["screens_per_pair"] == 2 and wide["chains_per_pair"] == 3
    assert chosen["alternative"] == 1 and chosen["label"]
    assert fv.search_policy(dataclasses.replace(calibration, search={"alternatives": 2}))[3] == 2


def _eval_runs(tmp_path, rng, names: tuple[str, ...], right, options: dict | None = None,
               flipped: float = 0.005, set_name: str = "set") -> list[str]:
    """Two `amr eval --out` runs of 600 results each over uniform features `names`, 40 scenes,
    labelled by right(features) with a share `flipped` of the labels flipped."""
    runs = []
    for part in range(2):
        rows = []
        for i in range(600):
            features = {name: float(rng.uniform(0.0, 1.0)) for name in names}
            rows.append({"id": f"val-s9-{i % 40:04d}_00_{part:02d}", "transform": np.eye(4).tolist(), "rre_deg": 0.0,
                         "info": features,
                         "success": {"3dmatch_rmse": bool(right(features)) ^ bool(rng.uniform() < flipped)}})
        tmp_path.mkdir(parents=True, exist_ok=True)
        path = tmp_path / f"run_{part}.json"
        path.write_text(json.dumps({"pairs": f"{set_name}{part}", "summary": {"primary": "3dmatch_rmse"},
                                    "options": options or {"extra": {}}, "rows": rows}))
        runs.append(str(path))
    return runs


def test_a_boosted_free_space_flag_is_fitted_exported_and_read_by_the_runtime(tiny, tmp_path, rng):
    """bench/fit_verification.py `fit-flag-boosted` on `amr eval` runs whose label needs an
    interaction (right when the inlier ratio is high AND the source violates little free space;
    one label in 200 flipped):
    its trees, run by onnxruntime from the bundle, give sklearn's probabilities and read the
    interaction; `install` checksums the graph, the runtime's `confidence` is the trees' where
    both clouds have a viewpoint, and an edited or unlisted graph is refused."""
    import argparse
    import sys

    pytest.importorskip("sklearn")
    pytest.importorskip("skl2onnx")
    from conftest import REPO_ROOT

    from amr.runtime.verification import FEATURE_NAMES, TreeEnsembleModel

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    runs = _eval_runs(tmp_path, rng, FEATURE_NAMES,
                      lambda features: features["inlier_ratio"] > 0.3 and features["free_space_src"] < 0.5)
    bundle = _calibrated_bundle(tiny, tmp_path / "boosted", _calibration())
    fv.fit_flag_boosted(argparse.Namespace(calibration=str(bundle / "calibration.json"), runs=runs, z=0.0,
                                           out=str(bundle / "calibration.json")))
    fv.install(argparse.Namespace(bundle=str(bundle)))
    calibration = Calibration.load(bundle / "calibration.json")
    trees = calibration.flag_free_space
    assert isinstance(trees, TreeEnsembleModel) and calibration.files == (fv.BOOSTED_FLAG_FILE,)
    assert 0.0 < calibration.registered_threshold_free_space < 1.0
    x, y, _ = fv.eval_rows(runs)
    assert np.abs(trees.probabilities(x) - fv.boosted_flag(x, y).predict_proba(x)[:, 1]).max() < 1e-6
    good = {name: 0.5 for name in FEATURE_NAMES} | {"inlier_ratio": 0.9, "free_space_src": 0.05}
    assert trees.probability(good) > 0.9
    assert trees.probability(good | {"free_space_src": 0.8}) < 0.1  # the same ratio, violating: wrong
    assert trees.probability(good | {"inlier_ratio": 0.1}) < 0.1
    assert calibration.confidence(good) == trees.probability(good)
    plain = {name: good[name] for name in CHECK_FEATURES}  # no viewpoint: the logistic flag answers
    assert calibration.confidence(plain) == (calibration.flag or calibration.verdict).probability(plain)
    with pytest.raises(CalibrationError, match="folder"):
        Calibration.from_dict(calibration.to_dict())

    runtime = Runtime.load(bundle)
    room = REPO_ROOT / "examples" / "synth_room"
    result = runtime.register(np.load(room / "source.npy"), np.load(room / "target.npy"),
                              RegistrationOptions(voxel_size=0.025))
    assert set(FREE_SPACE_FEATURES) <= set(result.quality)
    assert result.confidence == pytest.approx(trees.probability(result.quality), abs=1e-12)
    assert result.registered == (result.confidence >= calibration.registered_threshold_free_space)

    graph = bundle / fv.BOOSTED_FLAG_FILE
    intact = graph.read_bytes()
    graph.write_bytes(intact[:-1] + bytes([intact[-1] ^ 1]))
    with pytest.raises(BundleError, match=f"{fv.BOOSTED_FLAG_FILE} is corrupt"):
        Runtime.load(bundle)
    graph.write_bytes(intact)
    manifest = load_manifest(bundle)
    files = {k: v for k, v in manifest.files.items() if k != fv.BOOSTED_FLAG_FILE}
    write_manifest(bundle, dataclasses.replace(manifest, files=files))
    with pytest.raises(BundleError, match="lists no sha256"):
        Runtime.load(bundle)


def test_a_calibration_refuses_tree_models_it_cannot_read(tmp_path):
    """A tree model must name a graph beside the calibration that exists and loads, of a known kind."""
    from amr.runtime.verification import FEATURE_NAMES

    def written(flag: dict):
        data = {**_calibration().to_dict(), "flag_free_space": flag, "registered_threshold_free_space": 0.9}
        (tmp_path / "calibration.json").write_text(json.dumps(data))
        return tmp_path / "calibration.json"

    trees = {"kind": "onnx-trees", "file": "flag.onnx", "features": list(FEATURE_NAMES)}
    with pytest.raises(CalibrationError, match="missing"):
        Calibration.load(written(trees))
    with pytest.raises(CalibrationError, match="beside the calibration"):
        Calibration.load(written({**trees, "file": "../flag.onnx"}))
    with pytest.raises(CalibrationError, match="unknown model kind"):
        Calibration.load(written({**trees, "kind": "forest"}))
    (tmp_path / "flag.onnx").write_bytes(b"not a graph")
    with pytest.raises(CalibrationError, match="onnxruntime cannot load flag.onnx"):
        Calibration.load(written(trees))
    with pytest.raises(CalibrationError, match="unknown verification features"):
        Calibration.load(written({**trees, "features": ["magic"]}))


def test_search_evidence_counts_far_rivals_and_agreeing_priors_at_the_sources_centroid():
    """A rival is turned more than 10 deg from the result or moves the source's centroid more
    than 12 voxels away: measured at the centroid, not at the data frame's origin (a 5 deg turn
    about a centroid 100 m out is still the same answer)."""
    from amr.runtime.verification import SEARCH_FEATURES, search_evidence

    centre, voxel = np.array([100.0, 0.0, 0.0]), 0.025
    chosen = make_transform(np.eye(3), np.zeros(3))

    def about_centre(degrees: float, shift: float = 0.0) -> list:
        turn = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
        return make_transform(turn, centre - turn @ centre + [0.0, shift, 0.0]).tolist()

    def candidate(transform, score, screen_transform=None, screen_score=None, prior=None) -> dict:
        return {"refined": transform is not None, "transform": transform, "score": score,
                "screen_transform": screen_transform, "screen_score": screen_score,
                "prior_transform": prior if prior is not None else screen_transform}

    summary = {"chosen": 0, "stopped_after_first": False, "refined": 3, "candidates": [
        candidate(chosen.tolist(), 0.8, prior=about_centre(7.0, 0.5)),  # the chain turned its prior 7 deg
        candidate(about_centre(5.0), 0.7, about_centre(4.0), 0.9),            # the same answer
        candidate(about_centre(0.0, 13 * voxel), 0.6, about_centre(0.0, 11 * voxel), 0.5),  # slid: a rival
        candidate(None, None, about_centre(90.0), 0.4),                       # a screened turn
        candidate(None, None, about_centre(170.0), None),                     # not scored: not counted
    ]}
    evidence = search_evidence(summary, centre, voxel)
    assert tuple(evidence) == SEARCH_FEATURES
    assert evidence == {"first_accepted": 0.0, "chains_refined": 3.0, "rival_score": 0.6,
                        "rival_screen_score": 0.4, "agreeing_priors": 2.0, "chain_turn_deg": pytest.approx(7.0)}
    alone = {"chosen": 0, "stopped_after_first": True, "refined": 1,
             "candidates": [candidate(chosen.tolist(), 0.95, prior=chosen.tolist())]}
    assert search_evidence(alone, centre, voxel) == {"first_accepted": 1.0, "chains_refined": 1.0, "rival_score": 0.0,
                                                     "rival_screen_score": 0.0, "agreeing_priors": 0.0,
                                                     "chain_turn_deg": 0.0}


def test_search_flags_judge_default_searches_first_and_the_fit_reads_what_the_runtime_computed(tiny, tmp_path):
    """A flag over the search's evidence answers before the others for a search with the
    calibration's defaults; a single chain or a caller's prior is judged by the flag without it.
    The evidence the runtime computed is what the fitting tool recomputes from the result's
    summary and the pair's source."""
    import sys

    from conftest import REPO_ROOT

    from amr.runtime.verification import SEARCH_FEATURES, Flag

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    names = CHECK_FEATURES + SEARCH_FEATURES
    on_rivals = LogisticModel(names, (0.0,) * len(names), (1.0,) * len(names),
                              (0.0,) * len(CHECK_FEATURES) + (0.0, 0.0, -3.0, -2.0, 0.5, -0.1), 1.0)
    calibration = _calibration(accept_threshold=1.0, flags=(Flag(on_rivals, 0.7),))
    assert calibration.uses_search_evidence and not calibration.uses_free_space
    assert Calibration.from_dict(json.loads(json.dumps(calibration.to_dict()))) == calibration
    runtime = Runtime.load(_calibrated_bundle(tiny, tmp_path / "flagged", calibration))
    pair = tiny.pair_set.pairs[0]
    src, tgt = pair.load_source(), pair.load_target()

    result = runtime.register(src, tgt, RegistrationOptions(voxel_size=0.025))
    assert set(SEARCH_FEATURES) <= set(result.quality)
    assert result.quality["chains_refined"] == 2.0 and result.quality["first_accepted"] == 0.0  # refine_top 1
    assert result.confidence == on_rivals.probability(result.quality)
    assert result.registered == (result.confidence >= 0.7)
    row = {"id": pair.id, "info": {"hypotheses": result.search.summary(), "scale": result.scale.to_dict()}}
    recomputed = fv.FreeSpace(None).search_evidence({"pairs": str(tiny.pair_set.root), "options": {}}, row)
    assert recomputed == pytest.approx({name: result.quality[name] for name in SEARCH_FEATURES}, abs=0)

    for options in (RegistrationOptions(voxel_size=0.025, hypotheses=1),
                    RegistrationOptions(voxel_size=0.025, init=result.transform.tolist())):
        other = runtime.register(src, tgt, options)
        assert not set(SEARCH_FEATURES) & set(other.quality)
        assert other.confidence == calibration.verdict.probability(other.quality)
    assert fv.FreeSpace(None).search_evidence({"pairs": "-", "options": {"extra": {"hypotheses": "1"}}}, row) is None


def test_a_flag_over_the_structure_figures_gets_them_from_the_runtime_as_the_fit_recomputes_them(tiny, tmp_path):
    """A calibration whose flag reads the structure figures: the runtime computes them for the
    result it returns (they appear in its quality and decide its confidence), and the fitting
    tool, from the recorded transform and voxel and the pair alone, gets the same numbers."""
    import sys

    from conftest import REPO_ROOT

    from amr.runtime.verification import SEARCH_FEATURES, STRUCTURE_FEATURES, Flag

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    names = CHECK_FEATURES + SEARCH_FEATURES + STRUCTURE_FEATURES
    on_structure = LogisticModel(names, (0.0,) * len(names), (1.0,) * len(names),
                                 (0.0,) * (len(CHECK_FEATURES) + len(SEARCH_FEATURES)) + (4.0, 1.0, 2.0, 2.0, -1.0, -1.0),
                                 -1.0)
    calibration = _calibration(accept_threshold=1.0, flags=(Flag(on_structure, 0.5),))
    assert calibration.uses_structure and not _calibration().uses_structure
    bundle = _calibrated_bundle(tiny, tmp_path / "structured", calibration)
    runtime = Runtime.load(bundle)
    pair = tiny.pair_set.pairs[0]
    result = runtime.register(pair.load_source(), pair.load_target(), RegistrationOptions(voxel_size=0.025))
    assert set(STRUCTURE_FEATURES) <= set(result.quality)
    assert result.quality["structure_overlap"] > 0.0
    assert result.confidence == on_structure.probability(result.quality)
    run = {"pairs": str(tiny.pair_set.root), "options": {}}
    row = {"id": pair.id, "transform": result.transform.tolist(), "info": {"scale": result.scale.to_dict()}}
    cache = tmp_path / "structure.json"
    fitting = fv.FreeSpace(None, bundle=bundle, structure_cache=cache)
    recomputed = fitting.structure(run, row)
    assert recomputed == {name: result.quality[name] for name in STRUCTURE_FEATURES}
    fitting.save_structures()

    class WithoutPairs(fv.FreeSpace):
        def clouds(self, *args):
            raise AssertionError("the pair was read again")

    # kept in the cache file, which a later process reads instead of the pair
    assert WithoutPairs(None, bundle=bundle, structure_cache=cache).structure(run, row) == recomputed
    with pytest.raises(AssertionError, match="read again"):  # another transform is not in the cache
        moved = np.array(row["transform"]) @ make_transform(np.eye(3), np.array([0.1, 0.0, 0.0]))
        WithoutPairs(None, bundle=bundle, structure_cache=cache).structure(run, {**row, "transform": moved.tolist()})


def test_report_rescores_a_run_with_several_calibrations_in_one_pass(tiny, tmp_path, capsys):
    """bench/fit_verification.py `report` on an `amr eval`-shaped run of a real registration, with
    two calibrations: each line gives that calibration's verdict, the one the runtime returns
    with it (a flag over the search's evidence that registers the result, and one whose threshold
    nothing reaches), and two runs get a line for them together."""
    import argparse
    import sys

    from conftest import REPO_ROOT

    from amr.runtime.verification import SEARCH_FEATURES, Flag

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    names = CHECK_FEATURES + SEARCH_FEATURES
    model = LogisticModel(names, (0.0,) * len(names), (1.0,) * len(names), (0.0,) * len(names), 1.0)
    registers, refuses = (_calibration(accept_threshold=1.0, flags=(Flag(model, threshold),)) for threshold in (0.5, 1.1))
    bundle = _calibrated_bundle(tiny, tmp_path / "registers", registers)
    other = tmp_path / "refuses.json"
    other.write_text(json.dumps(refuses.to_dict()))
    pair = tiny.pair_set.pairs[0]
    result = Runtime.load(bundle).register(pair.load_source(), pair.load_target(), RegistrationOptions(voxel_size=0.025))
    assert result.registered and result.confidence == model.probability(result.quality)
    row = {"id": pair.id, "transform": result.transform.tolist(), "rre_deg": 1.0, "success": {"3dmatch_rmse": True},
           "info": {**{name: result.quality[name] for name in CHECK_FEATURES},
                    "hypotheses": result.search.summary(), "scale": result.scale.to_dict()}}
    runs = []
    for part in range(2):
        runs.append(tmp_path / f"run_{part}.json")
        runs[-1].write_text(json.dumps({"pairs": str(tiny.pair_set.root), "summary": {"primary": "3dmatch_rmse"},
                                        "options": {}, "rows": [row]}))

    fv.report(argparse.Namespace(calibration=[str(bundle / "calibration.json"), str(other)],
                                 runs=[str(r) for r in runs], bundle=str(bundle)))
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(line["run"], line["registered"]) for line in lines] == [
        (str(runs[0]), 1), (str(runs[0]), 0), (str(runs[1]), 1), (str(runs[1]), 0), ("together", 2), ("together", 0)]
    assert lines[4]["precision"] == 1.0 and lines[4]["recall"] == 1.0 and lines[5]["recall"] == 0.0


def test_the_search_flags_are_fitted_on_default_searches_exported_and_installed(tiny, tmp_path, rng):
    """`fit-flag-search` on runs whose label needs the search's evidence (right when the inlier
    ratio is high AND no far rival scored well): two graphs, with and without the free-space
    checks, each read by onnxruntime as sklearn fitted it and tried before the other flags; runs
    of another search are refused."""
    import argparse
    import sys

    pytest.importorskip("sklearn")
    pytest.importorskip("skl2onnx")
    from conftest import REPO_ROOT

    from amr.runtime.verification import (
        FEATURE_NAMES,
        SEARCH_FEATURES,
        STRUCTURE_FEATURES,
        TreeEnsembleModel,
    )

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    def right(features):
        return features["inlier_ratio"] > 0.3 and features["rival_score"] < 0.5

    # one label in 1000 flipped: 98% precision at 95% confidence is within the trees' reach; the
    # structure figures as a runtime records them (so the fit reads them, not the pairs)
    further = SEARCH_FEATURES + STRUCTURE_FEATURES
    runs = _eval_runs(tmp_path / "fit", rng, FEATURE_NAMES + further, right, flipped=0.001)
    # checked on runs not fitted on, of results without a viewpoint (the ones that flag judges)
    checked = _eval_runs(tmp_path / "check", rng, CHECK_FEATURES + further, right, flipped=0.0)
    bundle = _calibrated_bundle(tiny, tmp_path / "searched", _calibration())
    calibration_path = str(bundle / "calibration.json")
    fv.fit_flag_search(argparse.Namespace(calibration=calibration_path, runs=runs, check_runs=checked,
                                          out=calibration_path))
    fv.install(argparse.Namespace(bundle=str(bundle)))
    calibration = Runtime.load(bundle).calibration
    assert calibration.files == tuple(flag[0] for flag in fv.SEARCH_FLAGS)
    with_views, without = calibration.flags
    assert isinstance(with_views.model, TreeEnsembleModel) and isinstance(without.model, TreeEnsembleModel)
    assert with_views.model.features == FEATURE_NAMES + further
    assert without.model.features == CHECK_FEATURES + further
    assert calibration.uses_structure
    good = {name: 0.5 for name in FEATURE_NAMES + further} | {"inlier_ratio": 0.9, "rival_score": 0.1}
    for flag in calibration.flags:
        assert 0.0 < flag.threshold < 1.0
        assert flag.model.probability(good) > 0.9 > 0.1 > flag.model.probability(good | {"rival_score": 0.9})
    assert calibration.flag_for(good) is with_views
    unviewed = {name: good[name] for name in CHECK_FEATURES + further}
    assert calibration.flag_for(unviewed) is without
    plain = {name: good[name] for name in CHECK_FEATURES}
    assert calibration.confidence(plain) == calibration.verdict.probability(plain)
    with_views_record, without_record = calibration.provenance["flags"]
    assert with_views_record["rows"] == without_record["rows"] == 1200
    assert "check_rows" not in with_views_record or with_views_record["check_rows"] == 0
    # the flag without viewpoints judges the checked results: its threshold is raised to theirs where higher
    assert without_record["check_rows"] == 1200 and without_record["check_precision"] >= fv.TARGET_PRECISION
    assert without.threshold == max(without_record["threshold_check"], without_record["threshold_out_of_fold"])
    # where no threshold reaches the precision on the checked results, that flag registers nothing
    hopeless = _eval_runs(tmp_path / "hopeless", rng, CHECK_FEATURES + further, lambda f: False, flipped=0.0)
    fv.fit_flag_search(argparse.Namespace(calibration=calibration_path, runs=runs, check_runs=hopeless,
                                          out=str(tmp_path / "hopeless" / "calibration.json")))
    refused = Calibration.load(tmp_path / "hopeless" / "calibration.json")
    assert refused.flags[1].threshold == 1.0 and refused.registered(unviewed)[1] is False
    assert refused.flags[0].threshold == with_views.threshold  # the checked runs had nothing for it

    other = _eval_runs(tmp_path / "other", rng, FEATURE_NAMES, right=lambda f: True,
                       options={"extra": {"hypotheses": "1"}})
    with pytest.raises(SystemExit, match="other than the calibrated one"):
        fv.fit_flag_search(argparse.Namespace(calibration=calibration_path, runs=other, check_runs=[],
                                              out=str(tmp_path / "x.json")))


def test_the_scene_bootstrap_threshold_counts_a_scene_of_wrong_results_as_one_draw(rng):
    """bench/fit_verification.py scene_bootstrap_threshold: 200 scenes of 10 results, every result
    of two scenes wrong and fairly confident (as a room of square tables fools the flag on each of
    its pairs): the threshold stands above the one a Wilson bound over results (z = 1.645) gives,
    which takes those 20 results as independent, and its precision on the rows reaches the target;
    with the classes apart it sits in the gap; where nothing is right it registers nothing."""
    import sys

    from conftest import REPO_ROOT

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    scenes = np.repeat(np.arange(200), 10).astype(str)
    right = ~np.isin(scenes, ["5", "120"])
    confidences = np.where(right, rng.uniform(0.5, 1.0, len(scenes)), rng.uniform(0.5, 0.8, len(scenes)))
    wilson = fv.registered_threshold(confidences, right, 1.645)
    bootstrap = fv.scene_bootstrap_threshold(confidences, right, scenes)
    assert bootstrap > wilson
    called = confidences >= bootstrap
    assert right[called].mean() >= fv.TARGET_PRECISION and called.sum() > 1000
    threshold = fv.scene_bootstrap_threshold(np.where(right, 0.9, 0.1), right, scenes)
    assert 0.1 < threshold < 0.9
    assert fv.scene_bootstrap_threshold(confidences, np.zeros(len(right), bool), scenes) == 1.0


def test_fit_thresholds_raises_the_search_flags_thresholds_on_results_they_were_not_fitted_on(tiny, tmp_path, rng):
    """`fit-thresholds` after `fit-flag-search`: on fresh runs where the flag's least sure
    registered results are often wrong, its threshold rises to where the precision holds there
    (never falls), the graphs are kept, the installed bundle's runtime and model card read it, and
    runs of a set a flag was fitted on, or a calibration whose thresholds were set, are refused."""
    import argparse
    import sys

    pytest.importorskip("sklearn")
    pytest.importorskip("skl2onnx")
    from conftest import REPO_ROOT

    from amr.runtime.verification import FEATURE_NAMES, SEARCH_FEATURES, STRUCTURE_FEATURES

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    import fit_verification as fv

    def right(features):
        return features["inlier_ratio"] > 0.3 and features["rival_score"] < 0.5

    names = FEATURE_NAMES + SEARCH_FEATURES + STRUCTURE_FEATURES
    runs = _eval_runs(tmp_path / "fit", rng, names, right, flipped=0.001)
    bundle = _calibrated_bundle(tiny, tmp_path / "searched", _calibration())
    calibration_path = str(bundle / "calibration.json")
    fv.fit_flag_search(argparse.Namespace(calibration=calibration_path, runs=runs, check_runs=[], out=calibration_path))
    fitted = Calibration.load(bundle / "calibration.json")
    # fresh runs where the results the flag with viewpoints is least sure of among those it
    # registers are wrong one time in four (its fitted threshold promised 98%)
    fresh = _eval_runs(tmp_path / "fresh", rng, names, right, flipped=0.0, set_name="fresh")
    for path in fresh:
        run = json.loads(Path(path).read_text())
        confidences = fitted.flags[0].model.probabilities(np.array([[row["info"][n] for n in names]
                                                                    for row in run["rows"]]))
        unsure = (confidences >= fitted.flags[0].threshold) & (confidences < np.quantile(confidences, 0.75))
        for row, wrong in zip(run["rows"], unsure & (rng.uniform(size=len(unsure)) < 0.25), strict=True):
            row["success"]["3dmatch_rmse"] &= not wrong
        Path(path).write_text(json.dumps(run))
    out = tmp_path / "searched" / "thresholded.json"
    fv.fit_thresholds(argparse.Namespace(calibration=calibration_path, runs=fresh, confidence=0.95, draws=500,
                                         out=str(out)))
    thresholded = Calibration.load(out)
    with pytest.raises(SystemExit, match="fitted or checked on"):
        fv.fit_thresholds(argparse.Namespace(calibration=calibration_path, runs=runs, confidence=0.95, draws=500,
                                             out=str(tmp_path / "refused.json")))
    figures, evidence, labels, _ = fv._search_rows(fresh)
    for before, after, record, (file, _, needs_views, _) in zip(fitted.flags, thresholded.flags,
                                                               thresholded.provenance["flags"], fv.SEARCH_FLAGS,
                                                               strict=True):
        assert after.model.file == before.model.file == file
        assert after.threshold >= before.threshold and after.threshold == record["threshold"]
        assert record["threshold_fitted"] == before.threshold and record["thresholded_on"] == ["fresh0", "fresh1"]
        confidences = after.model.probabilities(fv.search_flag_columns(figures, evidence, needs_views))
        if after.threshold > before.threshold:
            assert labels[confidences >= after.threshold].mean() >= fv.TARGET_PRECISION
    with_views_before, with_views_after = fitted.flags[0], thresholded.flags[0]
    confidences = with_views_after.model.probabilities(fv.search_flag_columns(figures, evidence, True))
    assert labels[confidences >= with_views_before.threshold].mean() < fv.TARGET_PRECISION
    assert with_views_after.threshold > with_views_before.threshold
    # installed, the model card says on what and by which rule each threshold was set
    from amr.export.bundle import _calibration_lines

    (bundle / "calibration.json").write_text(out.read_text())
    fv.install(argparse.Namespace(bundle=str(bundle)))
    card = "\n".join(_calibration_lines(load_manifest(bundle), bundle))
    assert f"confidence >= {with_views_after.threshold:.3f}" in card
    assert "on 1200 validation results of 80 scenes it was not fitted on, for 98% precision in 95% of" in card
    assert Runtime.load(bundle).calibration.flags[0].threshold == with_views_after.threshold
    with pytest.raises(SystemExit, match="already set"):  # the installed one: the fitted threshold is gone
        fv.fit_thresholds(argparse.Namespace(calibration=calibration_path, runs=fresh, confidence=0.95, draws=500,
                                             out=str(out)))
