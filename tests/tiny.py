"""A tiny model configuration and a one-pair set, for tests that train or run real networks."""

import types
from pathlib import Path

import numpy as np
from conftest import structured_cloud

from amr.export.data.samples import AugmentConfig
from amr.export.nn.config import BackboneConfig, MatchingConfig, ModelConfig, TransformerConfig
from amr.export.train.config import ExperimentConfig, OptimConfig
from amr.geometry import PreprocessConfig, apply, invert, random_transform
from amr.io.pairsets import load_pair_set, save_cloud_npy, write_pair_set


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


def make_tiny_pair_set(tmp_path, rng):
    """Two overlapping crops of one structured scene, the source moved by a known transform."""
    scene = structured_cloud(rng, 8000) * 0.5  # a 1.5 m room: about 150 superpoints keep the test fast
    src_world, tgt = scene[scene[:, 0] < 1.1], scene[scene[:, 0] > 0.4]
    gt = random_transform(rng, 45, 0.5)
    src = apply(invert(gt), src_world)  # so that gt maps source into target
    pairs = [{"id": "tiny", "source": save_cloud_npy(tmp_path, "src.npy", src),
              "target": save_cloud_npy(tmp_path, "tgt.npy", tgt), "T_target_source": gt}]
    write_pair_set(tmp_path, pairs, "tiny")
    return load_pair_set(tmp_path)


def build_tiny_bundle(root: Path, num_steps: int = 2):
    """A tiny base model and num_steps (barely trained) step models, exported as a bundle to root/indoor.

    Returns a namespace with dir (the bundle), pair_set, base_path and steps (the step folder).
    Real graphs of the real code, small enough to build in about a minute.
    """
    from amr.cli import main
    from amr.export.bundle import export_bundle
    from amr.export.train.base import BaseTrainer

    root = Path(root)
    pair_set = make_tiny_pair_set(root / "pairs", np.random.default_rng(1234))
    base_path = BaseTrainer(tiny_config(), pair_set, None, root / "base").save()
    pairs = str(pair_set.root)
    assert main(["train", "steps", "--base", str(base_path), "--data", pairs, "--cache", str(root / "cache"),
                 "--iterations", "1", "--k", str(num_steps), "--out", str(root / "steps")]) == 0
    args = types.SimpleNamespace(base=base_path, steps=root / "steps", mode="amr", peal_steps=5,
                                 out=root / "indoor", name="tiny", version="test", val=pair_set.root,
                                 parity_pairs=1, results=None)
    assert export_bundle(args) == 0
    return types.SimpleNamespace(dir=root / "indoor", pair_set=pair_set, base_path=base_path, steps=root / "steps")
