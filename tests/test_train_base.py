"""The base network trains: losses fall on a tiny pair, resume is exact, inference runs without ground truth."""

import dataclasses

import numpy as np
import pytest
from tiny import make_tiny_pair_set, tiny_config

from amr.export.data.samples import PairSampleSource
from amr.export.networks import TorchStepNetworks
from amr.export.train.base import BaseTrainer
from amr.export.train.config import ExperimentConfig
from amr.geometry import apply
from amr.runtime.chain import ChainConfig, register_pair


@pytest.fixture
def tiny_pair_set(tmp_path, rng):
    return make_tiny_pair_set(tmp_path, rng)


def test_losses_fall_when_overfitting_one_pair(tiny_pair_set, tmp_path):
    trainer = BaseTrainer(tiny_config(), tiny_pair_set, None, tmp_path / "run")
    source = trainer.sample_source()
    sample = source[0]
    # the iteration stays 0, so every step also refines the same superpoint pairs
    losses = [trainer.train_step(sample) for _ in range(40)]
    assert all(loss is not None for loss in losses)
    first = np.mean([loss.coarse for loss in losses[:3]]), np.mean([loss.fine for loss in losses[:3]])
    last = np.mean([loss.coarse for loss in losses[-3:]]), np.mean([loss.fine for loss in losses[-3:]])
    assert last[0] < 0.8 * first[0], (first, last)
    assert last[1] < 0.9 * first[1], (first, last)


def test_resume_reproduces_the_next_step(tiny_pair_set, tmp_path):
    config = tiny_config(iterations=3)
    trainer = BaseTrainer(config, tiny_pair_set, None, tmp_path / "a")
    trainer.run()
    checkpoint = trainer.save()
    next_loss = trainer.train_step(trainer.sample_source()[trainer.iteration])

    resumed = BaseTrainer(config, tiny_pair_set, None, tmp_path / "b")
    resumed.load(checkpoint)
    assert resumed.iteration == 3
    assert resumed.config.preprocess.neighbor_limits == trainer.config.preprocess.neighbor_limits
    again = resumed.train_step(resumed.sample_source()[resumed.iteration])
    assert again.total == next_loss.total and again.coarse == next_loss.coarse


def test_samples_are_a_pure_function_of_the_iteration(tiny_pair_set):
    config = tiny_config()
    config = config.with_neighbor_limits((30, 30, 30))
    source = PairSampleSource(tiny_pair_set, config.preprocess, 0.05, config.augment, seed=3)
    a, b = source[5], source[5]
    assert np.array_equal(a.src.points_f, b.src.points_f) and np.array_equal(a.transform, b.transform)
    assert not np.array_equal(source[6].src.points_f, a.src.points_f)
    # the ground truth of the augmented sample still aligns the clouds
    moved = apply(a.transform, a.src.points_f)
    from scipy.spatial import cKDTree

    distances, _ = cKDTree(a.tgt.points_f).query(moved)
    assert np.mean(distances < 0.05) > 0.3


def test_inference_needs_no_ground_truth_and_returns_a_rigid_transform(tiny_pair_set, tmp_path):
    trainer = BaseTrainer(tiny_config(), tiny_pair_set, None, tmp_path / "run")
    pair = tiny_pair_set.pairs[0]
    networks = TorchStepNetworks(trainer.model)
    result = register_pair(networks, ChainConfig(trainer.config.preprocess), pair.load_source(), pair.load_target(),
                           schedule=())
    assert result.transform.shape == (4, 4) and np.isclose(np.linalg.det(result.transform[:3, :3]), 1.0)
    assert result.steps[0].num_correspondences > 0
    assert trainer.val_set is None and trainer.validate() == {}  # no validation set: nothing to log
    trainer.val_set = tiny_pair_set
    record = trainer.validate()
    assert record["val_pairs"] == 1 and 0.0 <= record["val_pir"] <= 1.0 and "val_rr_prior" not in record


def test_config_round_trips_through_json():
    config = tiny_config()
    assert ExperimentConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="must equal"):
        dataclasses.replace(config, preprocess=dataclasses.replace(config.preprocess, voxel_size=0.1))


def test_amr_base_method_runs_a_checkpoint_through_the_registry(tiny_pair_set, tmp_path):
    from amr.evaluation.methods import MethodOptions, available_methods, build_method

    assert "amr-base" in available_methods()
    trainer = BaseTrainer(tiny_config(), tiny_pair_set, None, tmp_path / "run")
    checkpoint = trainer.save()
    method = build_method("amr-base", MethodOptions(voxel_size=0.025, extra={"checkpoint": str(checkpoint)}))
    pair = tiny_pair_set.pairs[0]
    result = method(pair.load_source(), pair.load_target())
    assert result.transform.shape == (4, 4) and "time_encode_s" in result.info
    with pytest.raises(FileNotFoundError, match="amr train base"):
        build_method("amr-base", MethodOptions(extra={"checkpoint": str(tmp_path / "missing.pt")}))


def test_ground_truth_match_ratios_separate_the_truth_from_a_wrong_transform(tiny_pair_set):
    from amr.export.train.validation import ground_truth_match_ratios
    from amr.geometry import Correspondences, node_correspondences, prepare_cloud
    from amr.geometry.frames import ScaledFrame, transform_to_model_units

    config = tiny_config().with_neighbor_limits((30, 30, 30))
    pair = tiny_pair_set.pairs[0]
    src_points, tgt_points, gt = pair.load_source(), pair.load_target(), pair.T_target_source
    src_frame = ScaledFrame(src_points.mean(axis=0), 1.0)
    tgt_frame = ScaledFrame(tgt_points.mean(axis=0), 1.0)
    src = prepare_cloud(src_frame.to_model(src_points), config.preprocess)
    tgt = prepare_cloud(tgt_frame.to_model(tgt_points), config.preprocess)
    gt_model = transform_to_model_units(gt, src_frame, tgt_frame)
    # the model-frame truth really aligns the model-frame clouds
    assert np.allclose(apply(gt_model, src_frame.to_model(src_points[:5])), tgt_frame.to_model(apply(gt, src_points[:5])))
    truth = node_correspondences(src.points_f, tgt.points_f, src.patches, tgt.patches, gt_model, 0.05)
    true_src, true_tgt = truth.indices[:40, 0], truth.indices[:40, 1]
    moved = apply(gt_model, src.points_f[:50])
    exact = Correspondences(src.points_f[:50], moved, np.ones(50), np.zeros(50, dtype=np.int64))
    ratios = ground_truth_match_ratios(src.points_f, tgt.points_f, src.patches, tgt.patches, true_src, true_tgt, exact, gt_model, 0.05, 0.1)
    assert ratios == {"gt_patch_inlier_ratio": 1.0, "gt_inlier_ratio": 1.0}
    shifted = Correspondences(src.points_f[:50], moved + np.array([0.3, 0.0, 0.0]), np.ones(50),
                              np.zeros(50, dtype=np.int64))
    wrong_tgt = (true_tgt + len(tgt.points_c) // 2) % len(tgt.points_c)
    ratios = ground_truth_match_ratios(src.points_f, tgt.points_f, src.patches, tgt.patches, true_src, wrong_tgt, shifted, gt_model, 0.05, 0.1)
    assert ratios["gt_inlier_ratio"] == 0.0 and ratios["gt_patch_inlier_ratio"] < 0.3


def test_optim_override_on_resume_changes_the_learning_rate_and_is_logged(tiny_pair_set, tmp_path):
    trainer = BaseTrainer(tiny_config(iterations=2, decay_every=1, lr_decay=0.5), tiny_pair_set, None, tmp_path / "a")
    trainer.run()
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.25)
    trainer.override_optim(learning_rate=2e-3, validate_every=7)
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(2e-3 * 0.25)
    assert trainer.config.optim.validate_every == 7 and trainer.history[-1]["event"] == "optim_override"
    trainer.scheduler.step()
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(2e-3 * 0.125)
    with pytest.raises(ValueError, match="unknown optim"):
        trainer.override_optim(learnin_rate=1.0)


def test_parameter_order_is_backbone_first_as_checkpoints_expect():
    from amr.export.nn.model import RegistrationModel

    names = [name for name, _ in RegistrationModel(tiny_config().model).named_parameters()]
    assert names[0].startswith("backbone.") and names[-1].startswith("optimal_transport.")
    first_head = next(i for i, n in enumerate(names) if not n.startswith("backbone."))
    assert all(not n.startswith("backbone.") for n in names[first_head:])


def test_model_override_changes_a_parameter_free_setting_and_survives_resume(tiny_pair_set, tmp_path):
    trainer = BaseTrainer(tiny_config(iterations=1), tiny_pair_set, None, tmp_path / "a")
    trainer.run()
    trainer.apply_model_arguments(["matching.sinkhorn_iterations=7", "loss.log_scale=16"])
    assert trainer.model.optimal_transport.num_iterations == 7 and trainer.coarse_loss.log_scale == 16
    assert trainer.history[-1]["event"] == "model_override"
    checkpoint = trainer.save()
    resumed = BaseTrainer(tiny_config(iterations=1), tiny_pair_set, None, tmp_path / "b")
    resumed.load(checkpoint)
    assert resumed.model.optimal_transport.num_iterations == 7 and resumed.coarse_loss.log_scale == 16
    with pytest.raises(ValueError, match="SECTION.KEY"):
        resumed.apply_model_arguments(["transformer.hidden_dim=8"])


def test_a_pair_set_in_other_units_gives_the_same_sample_at_its_reference_voxel(tiny_pair_set, tmp_path):
    """The outdoor model is the indoor network trained on LiDAR sweeps scaled by its reference
    voxel: a pair set 20 times larger at a 20 times larger reference voxel is the same sample."""
    from amr.export.data.samples import make_sample
    from amr.io.pairsets import Pair, PairSet

    pair = tiny_pair_set.pairs[0]
    folder = tmp_path / "large"
    folder.mkdir()
    np.save(folder / "src.npy", pair.load_source() * 20)
    np.save(folder / "tgt.npy", pair.load_target() * 20)
    truth = np.array(pair.T_target_source, dtype=np.float64)
    truth[:3, 3] *= 20
    large = Pair(pair.id, folder / "src.npy", folder / "tgt.npy", truth)
    config = tiny_config().with_neighbor_limits((30, 30, 30))
    scaled = dataclasses.replace(config, reference_voxel=0.5)
    assert scaled.data_scale == pytest.approx(0.05)
    rng = np.random.default_rng
    a = make_sample(pair, config.preprocess, 0.05, config.augment, rng(4), config.data_scale)
    b = make_sample(large, scaled.preprocess, 0.05, scaled.augment, rng(4), scaled.data_scale)
    assert np.allclose(a.src.points_f, b.src.points_f, atol=1e-5) and np.allclose(a.transform, b.transform)
    assert np.array_equal(a.node_corr.indices, b.node_corr.indices)
    # and the trainer's validation reads the large set at its reference voxel: the same record
    small_run = BaseTrainer(config, tiny_pair_set, tiny_pair_set, tmp_path / "a")
    large_run = BaseTrainer(scaled, tiny_pair_set, PairSet("large", folder, "pairs_json", [large]), tmp_path / "b")
    large_run.model.load_state_dict(small_run.model.state_dict())
    small_record, large_record = small_run.validate(), large_run.validate()
    assert small_record["val_pir"] == pytest.approx(large_record["val_pir"])
    assert large_record["val_rte_med"] == pytest.approx(20 * small_record["val_rte_med"], rel=1e-4, nan_ok=True)


def test_up_rotations_turn_about_z_and_tilt_at_most_the_configured_angle():
    from amr.export.data.samples import AugmentConfig

    augment = AugmentConfig(rotation_deg=180.0, rotation_axis="up", tilt_deg=10.0)
    rng = np.random.default_rng(0)
    rotations = [augment.rotation(rng) for _ in range(300)]
    tilts = np.degrees([np.arccos(np.clip(r[2, 2], -1, 1)) for r in rotations])
    yaws = np.degrees([np.arctan2(r[1, 0], r[0, 0]) for r in rotations])
    assert tilts.max() <= 10.0 + 1e-9 and tilts.max() > 8.0
    assert yaws.min() < -150 and yaws.max() > 150  # the whole circle of headings
    assert all(np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0) for r in rotations)
    with pytest.raises(ValueError, match="rotation_axis"):
        AugmentConfig(rotation_axis="x")


def test_init_from_starts_a_new_run_from_another_runs_weights(tiny_pair_set, tmp_path):
    first = BaseTrainer(tiny_config(iterations=2), tiny_pair_set, None, tmp_path / "a")
    first.run()
    checkpoint = first.save()
    config = dataclasses.replace(tiny_config(iterations=5), reference_voxel=0.05).with_optim(learning_rate=5e-5)
    second = BaseTrainer(config, tiny_pair_set, None, tmp_path / "b")
    second.init_weights(checkpoint)
    assert second.iteration == 0 and second.config.reference_voxel == 0.05
    assert second.optimizer.param_groups[0]["lr"] == 5e-5
    for name, value in first.model.state_dict().items():
        assert np.array_equal(value.numpy(), second.model.state_dict()[name].numpy()), name
    assert second.history[-1]["event"] == "init_from" and second.history[-1]["checkpoint_iteration"] == 2
    other = dataclasses.replace(config, model=dataclasses.replace(
        config.model, transformer=dataclasses.replace(config.model.transformer, hidden_dim=16)))
    with pytest.raises(ValueError, match="differs"):
        BaseTrainer(other, tiny_pair_set, None, tmp_path / "c").init_weights(checkpoint)
