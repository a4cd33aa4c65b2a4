"""ONNX export, the model bundle and the torch-free runtime, on a tiny trained-shape model."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from amr.export.networks import TorchStepNetworks
from amr.export.train.steps import load_base, load_step_heads
from amr.runtime.bundle import BundleError, load_manifest
from amr.runtime.chain import encode_cloud, register_pair
from amr.runtime.onnx_networks import OnnxStepNetworks
from amr.runtime.runtime import RegistrationOptions, Runtime

pytest.importorskip("onnx")


@pytest.fixture(scope="module")
def tiny_bundle(shared_tiny_bundle):
    return shared_tiny_bundle


def test_structure_codes_are_computed_once_per_cloud_not_once_per_step(tiny_bundle, monkeypatch):
    import amr.runtime.chain as chain

    manifest = load_manifest(tiny_bundle.dir)
    networks = OnnxStepNetworks(tiny_bundle.dir, manifest)
    compute, calls = chain.structure_codes, []

    def counting(points, config, **kwargs):
        calls.append((len(points), config))
        return compute(points, config, **kwargs)

    monkeypatch.setattr(chain, "structure_codes", counting)
    pair = tiny_bundle.pair_set.pairs[0]
    result = register_pair(networks, manifest.chain, pair.load_source(), pair.load_target(), schedule=(1, 2))
    assert len(result.steps) >= 2  # the base step and at least one step model read the codes
    assert len(calls) == 2 and calls[0][0] != calls[1][0]  # the two clouds (of different sizes here), once each
    assert all(config == manifest.structure for _, config in calls)


def test_both_clouds_codes_in_two_threads_equal_the_serial_ones(tiny_bundle):
    from amr.geometry.structure import structure_codes
    from amr.runtime.chain import cloud_structure_codes, precompute_structure_codes

    manifest = load_manifest(tiny_bundle.dir)
    networks = OnnxStepNetworks(tiny_bundle.dir, manifest)
    pair = tiny_bundle.pair_set.pairs[0]
    clouds = [encode_cloud(networks, points, manifest.preprocess) for points in (pair.load_source(), pair.load_target())]
    precompute_structure_codes(clouds, manifest.structure, workers=2)
    for cloud in clouds:
        cached = cloud_structure_codes(cloud, manifest.structure)
        assert np.array_equal(cached, structure_codes(cloud.points_c, manifest.structure))


def test_two_threads_encode_both_clouds_at_once_as_one_after_the_other_would(tiny_bundle, monkeypatch):
    import threading

    runtime = Runtime.load(tiny_bundle.dir, threads=2)
    pair = tiny_bundle.pair_set.pairs[0]
    src_points, tgt_points = pair.load_source(), pair.load_target()
    encode, threads = runtime.encode, set()
    monkeypatch.setattr(runtime, "encode", lambda *a, **k: threads.add(threading.get_ident()) or encode(*a, **k))
    src, tgt = runtime._encode_both(src_points, tgt_points, 0.025)
    assert len(threads) == 2 and threading.get_ident() not in threads  # each cloud in a worker thread
    for together, alone in ((src, encode(src_points, 0.025, validated=True)),
                            (tgt, encode(tgt_points, 0.025, validated=True))):
        for name in ("points_f", "points_c", "feats_c", "feats_f"):
            assert np.array_equal(getattr(together, name), getattr(alone, name))


def test_structure_codes_in_row_chunks_equal_the_whole(tiny_bundle):
    manifest = load_manifest(tiny_bundle.dir)
    whole, chunked = (OnnxStepNetworks(tiny_bundle.dir, manifest, codes_chunk_rows=rows) for rows in (4096, 7))
    pair = tiny_bundle.pair_set.pairs[0]
    cloud = encode_cloud(whole, pair.load_source(), manifest.preprocess)
    assert len(cloud.points_c) > 7 * 2  # several chunks, the last one partial
    expected = whole.structure_codes(cloud)
    cloud.cache.clear()
    codes = chunked.structure_codes(cloud)
    assert codes.shape == (len(cloud.points_c), len(cloud.points_c), expected.shape[2])
    np.testing.assert_allclose(codes, expected, rtol=0, atol=1e-6)  # SIMD tails round differently


def test_bundle_has_every_graph_and_the_onnx_chain_equals_torch(tiny_bundle):
    manifest = load_manifest(tiny_bundle.dir)
    assert manifest.num_step_models == 2 and manifest.default_steps == 2
    assert sorted(manifest.files) == ["MODEL_CARD.md", "backbone.onnx", "step_0.onnx", "step_1.onnx", "step_2.onnx"]
    parity = manifest.provenance["parity"]
    assert parity["backbone"] < 1e-3 and parity["chain_identical_share"] == 1.0

    runtime = Runtime.load(tiny_bundle.dir)
    base, _ = load_base(tiny_bundle.base_path)
    assert manifest.structure == base.transformer.embedding.structure  # the codes the heads were trained on
    heads, _ = load_step_heads(tiny_bundle.steps)
    torch_networks = TorchStepNetworks(base, heads)
    pair = tiny_bundle.pair_set.pairs[0]
    src, tgt = pair.load_source(), pair.load_target()
    expected = register_pair(torch_networks, manifest.chain, src, tgt, schedule=(1, 2))
    result = runtime.register(src, tgt)
    assert len(result.chain.steps) == len(expected.steps)
    for ours, theirs in zip(result.chain.steps, expected.steps, strict=True):
        assert np.allclose(ours.transform, theirs.transform, atol=1e-5)
        assert ours.src_anchors == theirs.src_anchors
    payload = result.to_dict()
    assert np.allclose(np.array(payload["transform"]), result.transform)
    assert payload["model"] == {"name": "tiny", "version": "test"}
    from amr.runtime.verification import CHECK_FEATURES

    assert set(payload["quality"]) == {"inlier_ratio", "estimated_overlap", "num_inliers", *CHECK_FEATURES}
    # a bundle without a calibration gives no verdict rather than a made-up one
    assert payload["registered"] is None and payload["confidence"] is None


def test_runtime_units_steps_and_init(tiny_bundle):
    runtime = Runtime.load(tiny_bundle.dir)
    pair = tiny_bundle.pair_set.pairs[0]
    src, tgt, truth = pair.load_source(), pair.load_target(), pair.T_target_source
    metres = runtime.register(src, tgt, RegistrationOptions(steps=0))
    assert len(metres.chain.steps) == 1
    # millimetres, said either way, give the same transform with its translation in millimetres
    for options in (RegistrationOptions(steps=0, unit_scale=1 / 1024), RegistrationOptions(steps=0, voxel_size=25.6)):
        mm = runtime.register(1024 * src, 1024 * tgt, options)
        assert np.allclose(mm.transform[:3, :3], metres.transform[:3, :3], atol=1e-6)
        assert np.allclose(mm.transform[:3, 3], 1024 * metres.transform[:3, 3], atol=1e-3)
    started = runtime.register(src, tgt, RegistrationOptions(steps=1, init=truth))
    assert np.allclose(started.chain.steps[0].transform, truth)
    with pytest.raises(ValueError, match="2 step models"):
        runtime.register(src, tgt, RegistrationOptions(steps=3))
    with pytest.raises(ValueError, match="not both"):
        runtime.register(src, tgt, RegistrationOptions(voxel_size=0.025, unit_scale=1.0))


def test_the_manifests_reference_voxel_is_the_one_source_of_the_models_scale(tiny_bundle, tmp_path):
    import dataclasses
    import shutil

    from amr.runtime.bundle import seal_bundle, write_manifest

    copy = tmp_path / "coarser"
    shutil.copytree(tiny_bundle.dir, copy)
    manifest = load_manifest(copy)
    assert manifest.reference_voxel == 0.025
    # the same networks declared as trained on data twice as coarse (an outdoor model's 0.5 m is
    # the same kind of statement)
    write_manifest(copy, dataclasses.replace(manifest, reference_voxel=0.05))
    seal_bundle(copy)
    original, coarser = Runtime.load(tiny_bundle.dir), Runtime.load(copy)
    pair = tiny_bundle.pair_set.pairs[0]
    src, tgt = pair.load_source(), pair.load_target()
    # a voxel_size means the same to every bundle: the data's equivalent of the networks' 2.5 cm
    assert coarser.encode(src, 0.05).frame.scale == 0.5 and coarser.encode(src, 0.025).frame.scale == 1.0
    at_reference = original.register(src, tgt, RegistrationOptions(steps=1, voxel_size=0.05))
    same = coarser.register(src, tgt, RegistrationOptions(steps=1, voxel_size=0.05))
    assert np.allclose(same.transform, at_reference.transform, atol=1e-9)
    # what the reference voxel sets is the default scale of scans in metres (this bundle has no
    # calibration: the reference voxel itself), so metric scans reach the coarser model halved
    default = coarser.register(src, tgt, RegistrationOptions(steps=0))
    assert default.scale.voxel_size == 0.05
    assert original.register(src, tgt, RegistrationOptions(steps=0)).scale.voxel_size == 0.025
    assert np.allclose(default.transform, original.register(src, tgt, RegistrationOptions(steps=0, voxel_size=0.05)).transform,
                       atol=1e-9)


def test_a_corrupt_or_incomplete_bundle_is_refused_clearly(tiny_bundle, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(tiny_bundle.dir, broken)
    with open(broken / "step_1.onnx", "r+b") as f:
        f.seek(100)
        f.write(b"\x00\x01\x02")
    with pytest.raises(BundleError, match="step_1.onnx is corrupt"):
        Runtime.load(broken)
    (broken / "step_1.onnx").unlink()
    with pytest.raises(BundleError, match="step_1.onnx is missing"):
        Runtime.load(broken)
    shutil.copy(tiny_bundle.dir / "step_1.onnx", broken / "step_1.onnx")
    Runtime.load(broken)  # whole again
    # an edited manifest (a raised limit, valid JSON, the right format) is refused like an edited graph
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["limits"]["max_points"] *= 100
    (broken / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="manifest.json is corrupt.*bundle.sha256"):
        Runtime.load(broken)
    (broken / "bundle.sha256").unlink()
    with pytest.raises(BundleError, match="not sealed"):
        Runtime.load(broken)
    assert Runtime.load(broken, verify=False).manifest.limits.max_points == manifest["limits"]["max_points"]
    manifest["format_version"] = 99
    (broken / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="format version 99"):
        Runtime.load(broken)
    (broken / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        Runtime.load(broken)
    with pytest.raises(BundleError, match="not a model bundle"):
        Runtime.load(tmp_path / "nowhere")


def test_the_runtime_never_imports_torch(tiny_bundle):
    pair = tiny_bundle.pair_set.pairs[0]
    code = f"""
import sys, numpy as np
from amr.runtime.runtime import Runtime
from amr.cli import build_parser
runtime = Runtime.load({str(tiny_bundle.dir)!r})
result = runtime.register(np.load({str(pair.source)!r}), np.load({str(pair.target)!r}))
assert result.transform.shape == (4, 4)
build_parser()
assert "torch" not in sys.modules, "torch was imported"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_amr_register_runs_the_bundle_and_amr_onnx_k_through_eval(tiny_bundle, tmp_path, capsys):
    from amr.cli import main

    pair = tiny_bundle.pair_set.pairs[0]
    truth = tmp_path / "truth.txt"
    np.savetxt(truth, pair.T_target_source)
    out = tmp_path / "result.json"
    assert main(["register", str(pair.source), str(pair.target), "--bundle", str(tiny_bundle.dir), "--steps", "1",
                 "--init", str(truth), "--gt", str(truth), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert np.array(result["transform"]).shape == (4, 4) and len(result["steps"]) == 2
    assert np.allclose(result["steps"][0]["transform"], pair.T_target_source)
    assert result["model"]["name"] == "tiny" and "error_vs_gt" in result
    assert main(["eval", "--method", "amr-onnx-2", "--pairs", str(tiny_bundle.pair_set.root), "--quiet",
                 "--option", f"bundle={tiny_bundle.dir}"]) == 0
    assert "RR=" in capsys.readouterr().out


def test_amr_export_card_only_rewrites_the_card_and_keeps_the_graphs(tiny_bundle, tmp_path):
    import shutil

    from amr.cli import main

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle.dir, bundle)
    before = load_manifest(bundle)
    results = tmp_path / "results.md"
    results.write_text("| data | RR |\n|---|---|\n| measured here | 42.0% |\n")
    assert main(["export", "--card-only", "--out", str(bundle), "--results", str(results)]) == 0
    after = load_manifest(bundle)  # verifies every sha256, the new card's included
    assert "| measured here | 42.0% |" in (bundle / "MODEL_CARD.md").read_text()
    assert after.files["MODEL_CARD.md"] != before.files["MODEL_CARD.md"]
    assert {k: v for k, v in after.files.items() if k != "MODEL_CARD.md"} == \
        {k: v for k, v in before.files.items() if k != "MODEL_CARD.md"}


def test_a_peal_bundle_applies_its_one_step_model_every_step_like_torch(tiny_bundle, tmp_path):
    import types

    from amr.cli import main
    from amr.export.bundle import export_bundle

    pairs = str(tiny_bundle.pair_set.root)
    assert main(["train", "steps", "--base", str(tiny_bundle.base_path), "--data", pairs, "--iterations", "1",
                 "--k", "3", "--mode", "peal", "--one-way", "self", "--no-step-conditioning",
                 "--out", str(tmp_path / "steps")]) == 0
    args = types.SimpleNamespace(base=tiny_bundle.base_path, steps=tmp_path / "steps", mode="peal", peal_steps=3,
                                 out=tmp_path / "peal", name="tiny-peal", version="test", val=tiny_bundle.pair_set.root,
                                 parity_pairs=1, results=None)
    assert export_bundle(args) == 0
    manifest = load_manifest(tmp_path / "peal")
    assert manifest.mode == "peal" and manifest.num_step_models == 1 and manifest.default_steps == 3
    assert manifest.schedule(3) == (1, 1, 1)
    card = (tmp_path / "peal" / "MODEL_CARD.md").read_text()
    assert "PEAL-style" in card and "`step_1.onnx` (the step model, run at each of the K = 3 steps" in card
    with pytest.raises(ValueError, match=r"steps must be in 0\.\.32"):
        manifest.schedule(-1)
    with pytest.raises(ValueError, match=r"steps must be in 0\.\.32"):
        manifest.schedule(400_000_000)  # refused before a schedule of that length is built

    base, _ = load_base(tiny_bundle.base_path)
    heads, _ = load_step_heads(tmp_path / "steps", "peal")
    pair = tiny_bundle.pair_set.pairs[0]
    src, tgt = pair.load_source(), pair.load_target()
    expected = register_pair(TorchStepNetworks(base, heads), manifest.chain, src, tgt, schedule=(1, 1, 1))
    result = Runtime.load(tmp_path / "peal").register(src, tgt)
    assert [step.model for step in result.chain.steps] == [step.model for step in expected.steps]
    assert all(step.model == 1 for step in result.chain.steps[1:]) and len(result.chain.steps) >= 2
    np.testing.assert_allclose(result.transform, expected.transform, atol=1e-4)


def test_a_step_whose_anchors_were_seen_replays_its_output_instead_of_running_the_head(tiny_bundle, monkeypatch):
    import amr.runtime.chain as chain

    manifest = load_manifest(tiny_bundle.dir)
    networks = OnnxStepNetworks(tiny_bundle.dir, manifest)
    pair = tiny_bundle.pair_set.pairs[0]
    src, tgt = (encode_cloud(networks, points, manifest.preprocess) for points in (pair.load_source(), pair.load_target()))
    # the anchors of every step the same: every step after the first of each model is a replay
    fixed = (np.ones(len(src.points_c), dtype=bool), np.ones(len(tgt.points_c), dtype=bool))
    monkeypatch.setattr(chain, "step_anchors", lambda *args: fixed)
    match, calls = networks.match, []
    monkeypatch.setattr(networks, "match", lambda step_model, *args: calls.append(step_model) or match(step_model, *args))
    # no early stop, so the replays are seen: steps 1, 2, 1, 2 under the same anchors
    config = chain.ChainConfig(manifest.preprocess, manifest.chain.lgr, stop_rotation_deg=-1.0)
    result = chain.run_chain(networks, config, src, tgt, schedule=(1, 2, 1, 2))
    assert calls == [0, 1, 2]  # the base, then each step model once
    transforms = [step.transform for step in result.steps]
    assert np.array_equal(transforms[3], transforms[1]) and np.array_equal(transforms[4], transforms[2])
    fresh = chain.run_chain(networks, config, src, tgt, schedule=(1, 2))
    assert all(np.array_equal(a.transform, b.transform) for a, b in zip(fresh.steps, result.steps[:3], strict=True))


def test_kpconv_distances_split_by_coordinate_and_shared_per_stage_give_the_same_backbone_bit_for_bit(
        tiny_bundle, tmp_path):
    import importlib.util

    import onnx
    import onnxruntime as ort

    from amr.geometry import prepare_cloud
    from amr.runtime.onnx_networks import backbone_feed, make_session

    script = Path(__file__).resolve().parents[1] / "bench" / "split_kpconv_distances.py"
    spec = importlib.util.spec_from_file_location("split_kpconv_distances", script)
    split = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(split)
    manifest = load_manifest(tiny_bundle.dir)
    model = onnx.load(str(tiny_bundle.dir / manifest.backbone.file))
    kernels = sum(node.op_type == "ReduceL2" for node in model.graph.node)
    assert split.split_kernel_distances(model) == kernels > 0
    assert not any(node.op_type == "ReduceL2" for node in model.graph.node)
    # the blocks of a stage read one neighbour table and one kernel disposition
    assert split.share_identical_initializers(model) > 0
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp_path / "backbone.onnx"))
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(tmp_path / "backbone.onnx"), options, providers=["CPUExecutionProvider"])
    distances = sum(node.op_type == "Sqrt" for node in onnx.load(str(tmp_path / "optimized.onnx")).graph.node)
    assert distances < kernels  # onnxruntime now computes a stage's distances once, not once per block
    original, rewritten = (make_session(path, 1) for path in (tiny_bundle.dir / manifest.backbone.file,
                                                             tmp_path / "backbone.onnx"))
    for pair in tiny_bundle.pair_set.pairs[:2]:
        points = pair.load_source()
        feed = backbone_feed(prepare_cloud(points - points.mean(axis=0), manifest.preprocess), manifest.backbone.inputs)
        for a, b in zip(original.run(None, feed), rewritten.run(None, feed), strict=True):
            assert np.array_equal(a, b)


def test_kpconv_influences_as_one_product_a_stage_match_the_split_backbone_to_rounding(tiny_bundle, tmp_path):
    import importlib.util

    import onnx

    from amr.geometry import prepare_cloud
    from amr.runtime.onnx_networks import backbone_feed, make_session

    bench = Path(__file__).resolve().parents[1] / "bench"
    sys.path.insert(0, str(bench))
    try:
        spec = importlib.util.spec_from_file_location("gram_kpconv_distances", bench / "gram_kpconv_distances.py")
        gram = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(gram)
        import split_kpconv_distances as split
    finally:
        sys.path.remove(str(bench))
    manifest = load_manifest(tiny_bundle.dir)
    model = onnx.load(str(tiny_bundle.dir / manifest.backbone.file))
    assert gram.gram_kernel_distances(model) == 0  # it reads the split form only
    blocks = split.split_kernel_distances(model)
    split.share_identical_initializers(model)
    onnx.save(model, str(tmp_path / "split.onnx"))
    before = [node.op_type for node in model.graph.node]
    assert gram.gram_kernel_distances(model) == blocks > 0
    ops = [node.op_type for node in model.graph.node]
    # no coordinate left alone, the division by the kernel extent went into the product, and the
    # clip of 1 - d / sigma into the clip of the squared distance
    assert "Split" not in ops and ops.count("Sqrt") == blocks and ops.count("Div") == before.count("Div") - blocks
    assert ops.count("Clip") == before.count("Clip")
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp_path / "gram.onnx"))
    before, after = (make_session(tmp_path / name, 1) for name in ("split.onnx", "gram.onnx"))
    for pair in tiny_bundle.pair_set.pairs[:3]:
        points = pair.load_source()
        feed = backbone_feed(prepare_cloud(points - points.mean(axis=0), manifest.preprocess), manifest.backbone.inputs)
        for a, b in zip(before.run(None, feed), after.run(None, feed), strict=True):
            assert not np.isnan(b).any()
            assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()


def test_heads_projected_onto_a_code_basis_register_as_the_full_codes_do(tiny_bundle, tmp_path):
    import onnx

    from amr.geometry.metrics import rotation_error_deg

    out = tmp_path / "projected"
    script = Path(__file__).resolve().parents[1] / "bench" / "project_structure_codes.py"
    pairs = str(tiny_bundle.pair_set.root)
    run = subprocess.run([sys.executable, str(script), "--bundle", str(tiny_bundle.dir), "--out", str(out),
                          "--fit-pairs", pairs, "--pairs-per-set", "3", "--no-merged", "--check-pairs", pairs,
                          "--check-count", "2"], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    original, manifest = load_manifest(tiny_bundle.dir), load_manifest(out)
    rank = manifest.structure.head_code_dim
    assert manifest.format_version == 4 and manifest.version == f"{original.version}+codes{rank}"
    assert rank < original.structure.code_dim == 33  # fewer codes than the exact ones
    assert manifest.structure.without_basis() == original.structure
    for spec in manifest.steps:
        widths = {i.name: i.type.tensor_type.shape.dim[-1].dim_value for i in onnx.load(str(out / spec.file)).graph.input
                  if i.name.endswith("_codes")}
        assert widths == {"src_codes": rank, "tgt_codes": rank}
    full, projected = Runtime.load(tiny_bundle.dir), Runtime.load(out)
    assert full.networks.heads.keys() == projected.networks.heads.keys()
    for pair in tiny_bundle.pair_set.pairs[2:5]:  # pairs the basis was not fitted on
        src, tgt = pair.load_source(), pair.load_target()
        a = full.register(src, tgt, RegistrationOptions(voxel_size=0.025)).transform
        b = projected.register(src, tgt, RegistrationOptions(voxel_size=0.025)).transform
        assert rotation_error_deg(a[:3, :3], b[:3, :3]) < 1e-3 and np.abs(a[:3, 3] - b[:3, 3]).max() < 1e-4


def test_a_format_3_bundle_reads_without_a_basis_and_may_not_declare_one(tiny_bundle, tmp_path):
    import shutil

    from amr.runtime.bundle import MANIFEST_NAME, seal_bundle

    bundle = tmp_path / "v3"
    shutil.copytree(tiny_bundle.dir, bundle)
    data = json.loads((bundle / MANIFEST_NAME).read_text())
    data["format_version"] = 3
    data["structure"].pop("code_basis", None)
    (bundle / MANIFEST_NAME).write_text(json.dumps(data))
    seal_bundle(bundle)
    assert load_manifest(bundle).structure.code_basis is None
    data["structure"]["code_basis"] = [[1.0]] * 33
    (bundle / MANIFEST_NAME).write_text(json.dumps(data))
    seal_bundle(bundle)
    with pytest.raises(BundleError, match="format version 4"):
        load_manifest(bundle)


def test_idle_onnxruntime_threads_sleep_between_runs_unless_told_to_spin(tiny_bundle):
    from amr.runtime.onnx_networks import SessionSettings, session_options

    key = "session.intra_op.allow_spinning"
    assert session_options(2).get_session_config_entry(key) == "0"
    assert session_options(2, SessionSettings(allow_spinning=True)).get_session_config_entry(key) == "1"
    # onnxruntime accepts them: a two-thread runtime loads and registers
    runtime = Runtime.load(tiny_bundle.dir, threads=2)
    pair = tiny_bundle.pair_set.pairs[0]
    result = runtime.register(pair.load_source(), pair.load_target(), RegistrationOptions(voxel_size=0.025))
    assert result.transform.shape == (4, 4) and np.isfinite(result.transform).all()
