"""AMR's step models: one-way attention, step conditioning, degradation, the chain, step training."""

import dataclasses
import types

import numpy as np
import pytest
import torch
from test_nn_transformer import transformer_inputs
from tiny import make_tiny_pair_set, tiny_config

from amr.export.networks import TorchStepNetworks
from amr.export.nn.config import TransformerConfig
from amr.export.nn.transformer import GeometricTransformer
from amr.export.train.base import BaseTrainer
from amr.export.train.degradation import (
    accuracy_group,
    degrade,
    fixed_level,
    group_levels,
    model_levels,
    sample_level,
)
from amr.export.train.steps import (
    FeatureStore,
    PriorStore,
    StepExperimentConfig,
    StepTrainer,
    StepTrainingConfig,
    file_sha256,
    init_step_head,
    load_base,
    step_head_config,
)
from amr.geometry import LGRConfig, compose, is_rigid, random_transform, rotation_error_deg
from amr.runtime.chain import ChainConfig, register_pair, run_chain

ONE_WAY_CONFIG = TransformerConfig(input_dim=16, hidden_dim=32, output_dim=32, num_heads=2, blocks=("cross",),
                                   reduction="mean", sinusoid_dim=8, one_way=("self", "cross"))


# ---------------------------------------------------------------------- one-way attention
def test_one_way_step_leaves_anchor_rows_and_reads_only_anchor_keys():
    torch.manual_seed(0)
    block = GeometricTransformer(ONE_WAY_CONFIG).eval().blocks[0]
    queries, keys = torch.randn(9, 32), torch.randn(7, 32)
    query_anchors = torch.tensor([1, 0, 0, 1, 0, 1, 0, 0, 1], dtype=torch.bool)
    key_anchors = torch.tensor([1, 1, 0, 0, 1, 0, 0], dtype=torch.bool)
    with torch.no_grad():
        out = block.one_way_step(queries, keys, query_anchors, key_anchors)
        assert torch.equal(out[query_anchors], queries[query_anchors])
        assert (out[~query_anchors] - queries[~query_anchors]).abs().amax(dim=1).min() > 1e-3
        # non-anchor keys are never read; anchor keys are
        moved_non_anchor_keys = keys.clone()
        moved_non_anchor_keys[~key_anchors] += 5.0
        assert torch.allclose(block.one_way_step(queries, moved_non_anchor_keys, query_anchors, key_anchors), out)
        moved_anchor_keys = keys.clone()
        moved_anchor_keys[key_anchors] += 5.0
        assert not torch.allclose(block.one_way_step(queries, moved_anchor_keys, query_anchors, key_anchors), out)
        # a key cloud without anchors: nothing to attend to, nothing changes
        none = torch.zeros(7, dtype=torch.bool)
        assert torch.equal(block.one_way_step(queries, keys, query_anchors, none), queries)


def test_one_way_transformer_equals_plain_when_everything_is_anchor_and_differs_otherwise():
    torch.manual_seed(0)
    plain = GeometricTransformer(dataclasses.replace(ONE_WAY_CONFIG, one_way=())).eval()
    one_way = GeometricTransformer(ONE_WAY_CONFIG).eval()
    assert set(one_way.state_dict()) == set(plain.state_dict())  # one-way reuses the cross layer
    one_way.load_state_dict(plain.state_dict())
    src_points, tgt_points, src_feats, tgt_feats = transformer_inputs(10, 12)
    with torch.no_grad():
        expected = plain(src_points, tgt_points, src_feats, tgt_feats)
        all_src, all_tgt = torch.ones(10, dtype=torch.bool), torch.ones(12, dtype=torch.bool)
        same = one_way(src_points, tgt_points, src_feats, tgt_feats, src_anchor_mask=all_src, tgt_anchor_mask=all_tgt)
        some_src = torch.arange(10) < 4
        some_tgt = torch.arange(12) >= 6
        other = one_way(src_points, tgt_points, src_feats, tgt_feats, src_anchor_mask=some_src,
                        tgt_anchor_mask=some_tgt)
    assert torch.allclose(same[0], expected[0], atol=1e-6) and torch.allclose(same[1], expected[1], atol=1e-6)
    assert not torch.allclose(other[0], expected[0], atol=1e-3)
    with pytest.raises(ValueError, match="anchor"):
        one_way(src_points, tgt_points, src_feats, tgt_feats)


def test_step_conditioning_starts_neutral_and_learns_per_step():
    torch.manual_seed(0)
    config = dataclasses.replace(ONE_WAY_CONFIG, one_way=(), num_steps=5)
    model = GeometricTransformer(config).eval()
    plain = GeometricTransformer(dataclasses.replace(config, num_steps=0)).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if "step_conditioning" not in k})
    inputs = transformer_inputs(6, 8)
    with torch.no_grad():
        a = model(*inputs, step_index=torch.tensor(1))
        assert torch.allclose(a[0], plain(*inputs)[0], atol=1e-6)  # zero-initialised offsets
        torch.nn.init.normal_(model.step_conditioning.per_block.weight)
        b1, b3 = model(*inputs, step_index=torch.tensor(1)), model(*inputs, step_index=torch.tensor(3))
    assert not torch.allclose(b1[0], b3[0], atol=1e-4)
    with pytest.raises(ValueError, match="step_index"):
        model(*inputs)


# ---------------------------------------------------------------------- degradation
def test_degradation_returns_prior_and_truth_at_the_ends_with_monotone_error(rng):
    truth = random_transform(rng, 180, 1.0)
    prior = compose(truth, random_transform(rng, 60, 0.8))
    assert np.allclose(degrade(prior, truth, 0, 1000), prior)
    assert np.allclose(degrade(prior, truth, 1000, 1000), truth, atol=1e-9)
    levels = range(0, 1001, 50)
    rotation = [float(rotation_error_deg(degrade(prior, truth, t, 1000)[:3, :3], truth[:3, :3])) for t in levels]
    translation = [float(np.linalg.norm(degrade(prior, truth, t, 1000)[:3, 3] - truth[:3, 3])) for t in levels]
    assert all(a > b for a, b in zip(rotation, rotation[1:], strict=False))
    assert all(a > b for a, b in zip(translation, translation[1:], strict=False))
    assert np.allclose(rotation, rotation[0] * (1 - np.array(levels) / 1000), atol=1e-6)  # linear in alpha
    # noise degradation: the same error sizes at each level, in another direction
    for tau in (0, 300, 900):
        noisy = degrade(prior, truth, tau, 1000, "noise", np.random.default_rng(tau))
        slerp = degrade(prior, truth, tau, 1000)
        assert is_rigid(noisy)
        assert np.isclose(rotation_error_deg(noisy[:3, :3], truth[:3, :3]),
                          rotation_error_deg(slerp[:3, :3], truth[:3, :3]), atol=1e-5)
        assert np.isclose(np.linalg.norm(noisy[:3, 3] - truth[:3, 3]), np.linalg.norm(slerp[:3, 3] - truth[:3, 3]))
    assert np.array_equal(degrade(prior, truth, 700, 1000, "prior"), prior)
    with pytest.raises(ValueError, match="degradation"):
        degrade(prior, truth, 5, 1000, "euler")


def test_accuracy_groups_follow_the_ceiling_rule(rng):
    assert [accuracy_group(t, 1000, 5) for t in (0, 1, 200, 201, 999, 1000)] == [0, 1, 1, 2, 5, 5]
    assert group_levels(1, 1000, 5) == (1, 200) and group_levels(5, 1000, 5) == (801, 1000)
    assert group_levels(2, 10, 3) == (4, 6)  # ceil(t * 3 / 10) == 2 for t in 4..6
    draws = [sample_level(3, 1000, 5, rng) for _ in range(500)]
    assert min(draws) >= 401 and max(draws) <= 600 and len(set(draws)) > 100


def test_fixed_levels_are_the_released_codes_weights(rng):
    # REFERENCE_NOTES: w = sqrt(alpha_bar_T) at T = 999/800/600/400/200 is 0.006/0.039/0.160/0.440/0.810.
    assert [fixed_level(k, 1000, 5) for k in range(1, 6)] == [6, 39, 160, 440, 810]
    assert model_levels(4, 1000, 5, "fixed") == (440, 440) and model_levels(4, 1000, 5) == group_levels(4, 1000, 5)
    assert {sample_level(2, 1000, 5, rng, "fixed") for _ in range(20)} == {39}
    levels = [fixed_level(k, 1000, 3) for k in range(1, 4)]
    assert levels == sorted(levels) and 0 <= levels[0] < 20 and levels[-1] < 1000
    with pytest.raises(ValueError, match="unknown level schedule"):
        model_levels(1, 1000, 5, "cosine")


# ---------------------------------------------------------------------- the chain
@pytest.fixture
def tiny_base(tmp_path, rng):
    pair_set = make_tiny_pair_set(tmp_path / "pairs", rng)
    trainer = BaseTrainer(tiny_config(), pair_set, None, tmp_path / "base")
    path = trainer.save()
    base, config = load_base(path)
    return types.SimpleNamespace(pair_set=pair_set, path=path, base=base, config=config)


def step_config(tiny_base, k=1, **steps) -> StepExperimentConfig:
    steps = StepTrainingConfig(num_steps=2, min_anchor_points=10, **steps)
    return StepExperimentConfig(
        name="tiny-step", step_model=k, steps=steps, model=step_head_config(tiny_base.config.model, steps),
        preprocess=tiny_base.config.preprocess, base_checkpoint=str(tiny_base.path),
        base_sha256=file_sha256(tiny_base.path),
        optim=dataclasses.replace(tiny_base.config.optim, iterations=3, learning_rate=1e-3),
    )


def test_chain_runs_every_prior_kind_and_reports_each_step(tiny_base):
    steps = StepTrainingConfig(num_steps=2)
    heads = [init_step_head(tiny_base.base, step_head_config(tiny_base.config.model, steps)) for _ in range(2)]
    networks = TorchStepNetworks(tiny_base.base, heads)
    chain = ChainConfig(tiny_base.config.preprocess, LGRConfig(), stop_rotation_deg=0.0, stop_translation=0.0)
    pair = tiny_base.pair_set.pairs[0]
    src, tgt, truth = pair.load_source(), pair.load_target(), pair.T_target_source

    result = register_pair(networks, chain, src, tgt, schedule=(1, 2), prior=truth)
    assert [s.step for s in result.steps] == [0, 1, 2] and [s.model for s in result.steps] == [None, 1, 2]
    assert np.allclose(result.steps[0].transform, truth)
    assert all(s.src_anchors > 0 and s.tgt_anchors > 0 for s in result.steps[1:])
    assert is_rigid(result.transform) and not result.stopped_early
    assert 0.0 <= result.estimated_overlap <= 1.0

    base_only = register_pair(networks, chain, src, tgt, schedule=(), prior="base")
    assert len(base_only.steps) == 1 and base_only.steps[0].model == 0
    identity = register_pair(networks, chain, src, tgt, schedule=(1,), prior="identity")
    assert np.allclose(identity.steps[0].transform, np.eye(4))
    # a wide tolerance stops the chain after its first step
    lenient = dataclasses.replace(chain, stop_rotation_deg=1e9, stop_translation=1e9)
    stopped = register_pair(networks, lenient, src, tgt, schedule=(1, 2), prior=truth)
    assert len(stopped.steps) == 2 and stopped.stopped_early
    with pytest.raises(ValueError, match="prior"):
        register_pair(networks, chain, src, tgt, schedule=(1,), prior="random")
    with pytest.raises(ValueError, match="step model 3"):
        register_pair(networks, chain, src, tgt, schedule=(3,), prior=truth)


def test_chain_maps_the_callers_units_to_the_model_and_back(tiny_base):
    networks = TorchStepNetworks(tiny_base.base)
    chain = ChainConfig(tiny_base.config.preprocess)
    pair = tiny_base.pair_set.pairs[0]
    src, tgt = pair.load_source(), pair.load_target()
    metres = register_pair(networks, chain, src, tgt, schedule=(), voxel_size=0.025)
    # the same scans in units 32 times smaller (a power of two, so the model sees identical inputs)
    scaled = register_pair(networks, chain, 32 * src, 32 * tgt, schedule=(), voxel_size=0.025 * 32)
    assert np.allclose(scaled.transform[:3, :3], metres.transform[:3, :3], atol=1e-9)
    assert np.allclose(scaled.transform[:3, 3], 32 * metres.transform[:3, 3], atol=1e-6)


# ---------------------------------------------------------------------- step training
def step_trainer(tiny_base, tmp_path, name, **steps) -> StepTrainer:
    config = step_config(tiny_base, **steps)
    features = FeatureStore(tiny_base.base, config.preprocess, config.base_sha256, tmp_path / "cache")
    chain = ChainConfig(config.preprocess)
    priors = PriorStore(features, chain, tmp_path / "cache", "tiny")
    return StepTrainer(config, tiny_base.base, features, priors, tiny_base.pair_set, tiny_base.pair_set, priors,
                       tmp_path / name)


def test_base_priors_are_cached_on_disk_and_leave_no_per_scan_tensors_in_memory(tiny_base, tmp_path):
    config = step_config(tiny_base)
    features = FeatureStore(tiny_base.base, config.preprocess, config.base_sha256, tmp_path / "cache")
    chain = ChainConfig(config.preprocess)
    priors = PriorStore(features, chain, tmp_path / "cache", "tiny")
    pair = tiny_base.pair_set.pairs[0]
    prior = priors.get(pair)
    src, tgt = features.pair(pair)
    # the chain's per-scan tensors (structure codes, several MB a scan) must not stay behind for
    # every training scan
    assert not src.cache and not tgt.cache
    priors.save()
    assert np.array_equal(PriorStore(features, chain, tmp_path / "cache", "tiny").priors[pair.id], prior.tolist())
    assert not list((tmp_path / "cache").rglob("*.tmp"))


def test_step_head_losses_fall_on_one_pair_and_the_backbone_stays_frozen(tiny_base, tmp_path):
    trainer = step_trainer(tiny_base, tmp_path, "run")
    backbone_before = {k: v.clone() for k, v in tiny_base.base.backbone.state_dict().items()}
    sample = trainer.sample_source()[0]
    assert 1 <= sample.tau <= 500  # group 1 of 2
    assert sample.src_anchor_mask.shape == (len(sample.src.points_c),) and sample.src_anchor_mask.any()
    losses = [trainer.train_step(sample) for _ in range(30)]
    first, last = np.mean([loss.coarse for loss in losses[:3]]), np.mean([loss.coarse for loss in losses[-3:]])
    assert last < 0.8 * first, (first, last)
    # the fine features are the frozen backbone's: only the Sinkhorn dustbin score can move them
    assert abs(losses[-1].fine - losses[0].fine) < 0.1 * losses[0].fine
    for key, value in tiny_base.base.backbone.state_dict().items():
        assert torch.equal(value, backbone_before[key])
    record = trainer.validate()
    assert 0.0 <= record["val_rr"] <= 1.0 and record["val_tau"] == 250


def test_step_training_resumes_exactly_and_encodes_each_scan_once(tiny_base, tmp_path):
    trainer = step_trainer(tiny_base, tmp_path, "a")
    trainer.run()
    checkpoint = trainer.save()
    next_loss = trainer.train_step(trainer.sample_source()[trainer.iteration])
    encoded = sorted((tmp_path / "cache").rglob("*.npz"))
    assert len(encoded) == 2  # one pair: two scans

    resumed = step_trainer(tiny_base, tmp_path, "b")
    resumed.load(checkpoint)
    assert resumed.iteration == 3
    again = resumed.train_step(resumed.sample_source()[resumed.iteration])
    assert again.total == next_loss.total
    with pytest.raises(ValueError, match="step configuration"):
        step_trainer(tiny_base, tmp_path, "c", degradation="noise").load(checkpoint)


def test_train_steps_command_and_the_amr_and_peal_methods(tiny_base, tmp_path):
    from amr.cli import main
    from amr.evaluation.methods import MethodOptions, build_method

    pairs = str(tiny_base.pair_set.root)
    common = ["train", "steps", "--base", str(tiny_base.path), "--data", pairs, "--val", pairs,
              "--cache", str(tmp_path / "cache"), "--iterations", "2", "--out", str(tmp_path / "steps")]
    assert main([*common, "--k", "2"]) == 0
    assert main([*common, "--mode", "peal", "--one-way", "self", "--no-step-conditioning"]) == 0
    assert {p.name for p in (tmp_path / "steps").iterdir()} == {"step_1", "step_2", "peal"}
    pair = tiny_base.pair_set.pairs[0]
    extra = {"checkpoint": str(tiny_base.path), "steps_dir": str(tmp_path / "steps"), "stop_rotation_deg": 0.0}
    amr = build_method("amr-2", MethodOptions(extra=extra))(pair.load_source(), pair.load_target())
    assert amr.info["steps_run"] == 2 and len(amr.info["step_transforms"]) == 3
    peal = build_method("peal-3", MethodOptions(extra=extra))(pair.load_source(), pair.load_target())
    assert peal.info["steps_run"] == 3
    with pytest.raises(ValueError, match="needs 5 step models"):
        build_method("amr-5", MethodOptions(extra=extra))
    # a rerun finds the models done and trains nothing
    assert main([*common, "--k", "2"]) == 0

    # AMR heads started from the PEAL model: its weights, and a neutral step embedding
    peal_checkpoint = tmp_path / "steps" / "peal" / "latest.pt"
    warm = init_step_head(tiny_base.base, step_config(tiny_base).model, peal_checkpoint)
    peal_state = torch.load(peal_checkpoint, weights_only=False)["model"]
    for name, value in warm.state_dict().items():
        if name.startswith("transformer.step_conditioning."):
            assert name not in peal_state
        else:
            assert torch.equal(value, peal_state[name]), name
    assert not torch.equal(peal_state["transformer.out_proj.weight"],
                           tiny_base.base.state_dict()["transformer.out_proj.weight"])  # PEAL training moved it
    warm_out = tmp_path / "warm"
    warm = [*common[:-1], str(warm_out), "--k", "2", "--init-from", str(peal_checkpoint)]
    assert main([*warm, "--models", "2"]) == 0  # a subset: what a second process trains beside the first
    assert [p.name for p in warm_out.iterdir()] == ["step_2"]
    warm_state = torch.load(warm_out / "step_2" / "latest.pt", weights_only=False)
    assert warm_state["config"]["init_from"] == str(peal_checkpoint)
    with pytest.raises(SystemExit, match="step models 1..2"):
        main([*warm, "--models", "3"])


def test_chain_with_trained_heads_runs_through_run_chain(tiny_base, tmp_path):
    trainer = step_trainer(tiny_base, tmp_path, "run")
    networks = TorchStepNetworks(tiny_base.base, [trainer.model.eval()])
    pair = tiny_base.pair_set.pairs[0]
    src, tgt = trainer.features.pair(pair)
    result = run_chain(networks, ChainConfig(trainer.config.preprocess), src, tgt, schedule=(1,),
                       prior=pair.T_target_source)
    assert result.steps[1].src_anchors == int(trainer.sample_source().make(pair, 1000, None).src_anchor_mask.sum())
