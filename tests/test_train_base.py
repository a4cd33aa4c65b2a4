"""The base network trains: losses fall on a tiny pair, resume is exact, inference runs without ground truth."""

import dataclasses

import numpy as np
import pytest
from conftest import structured_cloud

from export.data.samples import AugmentConfig, PairSampleSource
from export.inference import register_with_model
from export.nn.config import BackboneConfig, MatchingConfig, ModelConfig, TransformerConfig
from export.train.base import BaseTrainer
from export.train.config import ExperimentConfig, OptimConfig
from service.geometry import LGRConfig, PreprocessConfig, apply, invert, random_transform
from service.io.pairsets import load_pair_set, save_cloud_npy, write_pair_set


def tiny_config(**optim) -> ExperimentConfig:
    return ExperimentConfig(
        name="tiny",
        model=ModelConfig(
            backbone=BackboneConfig(num_stages=3, voxel_size=0.05, init_dim=16, stage_widths=(32, 64, 128),
                                    output_dim_f=32, group_norm_groups=4),
            transformer=TransformerConfig(input_dim=128, hidden_dim=32, output_dim=32, num_heads=2,
                                          blocks=("self", "cross"), reduction="mean", sinusoid_dim=16),
            matching=MatchingConfig(num_correspondences=64, sinkhorn_iterations=20, max_train_correspondences=32),
        ),
        preprocess=PreprocessConfig(voxel_size=0.05, num_stages=3, neighbor_limits=(), fine_stage=0,
                                    patch_size=16, max_points=5000),
        augment=AugmentConfig(rotation_deg=30.0, noise_sigma=0.002, crop_probability=0.0),
        optim=OptimConfig(learning_rate=1e-3, num_workers=0, log_every=1000, validate_every=10**9,
                          checkpoint_every_s=10**9, **optim),
    )


@pytest.fixture
def tiny_pair_set(tmp_path, rng):
    """Two overlapping crops of one structured scene, the source moved by a known transform."""
    scene = structured_cloud(rng, 8000) * 0.5  # a 1.5 m room: about 150 superpoints keep the test fast
    src_world, tgt = scene[scene[:, 0] < 1.1], scene[scene[:, 0] > 0.4]
    gt = random_transform(rng, 45, 0.5)
    src = apply(invert(gt), src_world)  # so that gt maps source into target
    pairs = [{"id": "tiny", "source": save_cloud_npy(tmp_path, "src.npy", src),
              "target": save_cloud_npy(tmp_path, "tgt.npy", tgt), "T_target_source": gt}]
    write_pair_set(tmp_path, pairs, "tiny")
    return load_pair_set(tmp_path)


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
    transform, info = register_with_model(trainer.model, trainer.config.preprocess, LGRConfig(),
                                          pair.load_source(), pair.load_target())
    assert transform.shape == (4, 4) and np.isclose(np.linalg.det(transform[:3, :3]), 1.0)
    assert info["num_node_correspondences"] > 0


def test_config_round_trips_through_json():
    config = tiny_config()
    assert ExperimentConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="must equal"):
        dataclasses.replace(config, preprocess=dataclasses.replace(config.preprocess, voxel_size=0.1))


def test_amr_base_method_runs_a_checkpoint_through_the_registry(tiny_pair_set, tmp_path):
    from service.evaluation.methods import MethodOptions, available_methods, build_method

    assert "amr-base" in available_methods()
    trainer = BaseTrainer(tiny_config(), tiny_pair_set, None, tmp_path / "run")
    checkpoint = trainer.save()
    method = build_method("amr-base", MethodOptions(voxel_size=0.025, extra={"checkpoint": str(checkpoint)}))
    pair = tiny_pair_set.pairs[0]
    result = method(pair.load_source(), pair.load_target())
    assert result.transform.shape == (4, 4) and "time_network_s" in result.info
    with pytest.raises(FileNotFoundError, match="amr train base"):
        build_method("amr-base", MethodOptions(extra={"checkpoint": str(tmp_path / "missing.pt")}))
