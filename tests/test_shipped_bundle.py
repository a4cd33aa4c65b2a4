"""The shipped bundle (models/indoor) on real inputs: what a fresh checkout does with no training.

These run the real product model through the torch-free runtime, on the committed example
pairs: a real Stanford bunny pair and a synthetic indoor pair from the held-out test split.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from amr.geometry import relative_rotation_error, relative_translation_error
from amr.io.errors import InvalidPointCloudError
from amr.runtime.bundle import DEFAULT_BUNDLE, load_manifest
from amr.runtime.runtime import RegistrationOptions, Runtime
from amr.runtime.scale import ScaleError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def runtime():
    return Runtime.load()


def load_example(name: str):
    folder = EXAMPLES / name
    return (np.load(folder / "source.npy"), np.load(folder / "target.npy"),
            np.loadtxt(folder / "T_target_source.txt"))


def test_the_default_bundle_is_the_shipped_one_and_verifies():
    manifest = load_manifest(DEFAULT_BUNDLE)
    assert manifest.name == "indoor" and manifest.default_steps >= 1
    assert set(manifest.files) >= {"backbone.onnx", "step_0.onnx", "MODEL_CARD.md"}


def test_shipped_bundle_registers_the_synthetic_room_pair(runtime):
    src, tgt, truth = load_example("synth_room")
    result = runtime.register(src, tgt)
    assert len(result.chain.steps) >= 2  # the base estimate and at least one AMR step
    assert relative_rotation_error(result.transform, truth) < 3.0
    assert relative_translation_error(result.transform, truth) < 0.1  # metres
    assert result.quality["inlier_ratio"] > 0.2 and result.quality["estimated_overlap"] > 0.3


def test_shipped_bundle_registers_the_real_bunny_pair_at_its_scale(runtime):
    src, tgt, truth = load_example("bunny")
    # The bunny is 0.15 m across: a 2 mm voxel maps it to a room-sized cloud in model units.
    result = runtime.register(src, tgt, RegistrationOptions(voxel_size=0.002))
    assert relative_rotation_error(result.transform, truth) < 5.0
    assert relative_translation_error(result.transform, truth) < 0.005  # metres: 5 mm on a 15 cm object
    refined = runtime.register(src, tgt, RegistrationOptions(voxel_size=0.002, refine="icp"))
    assert relative_rotation_error(refined.transform, truth) < 1.0
    assert relative_translation_error(refined.transform, truth) < 0.002


# --- issue 16: hypotheses, verification, calibrated flag, automatic scale, large clouds ---

def test_the_shipped_bundle_carries_a_checksummed_calibration(runtime):
    manifest = load_manifest(DEFAULT_BUNDLE)
    assert manifest.calibration == "calibration.json" and "calibration.json" in manifest.files
    calibration = runtime.calibration
    assert calibration is not None and calibration.scale_range is not None
    assert 0.0 < calibration.registered_threshold < 1.0
    assert calibration.search["hypotheses"] >= 2


def test_metres_and_millimetres_give_the_same_transform_with_no_options(runtime):
    src, tgt, truth = load_example("synth_room")
    metres = runtime.register(src, tgt)
    millimetres = runtime.register(src * 1000.0, tgt * 1000.0)
    assert metres.scale.strategy == "auto-units" and metres.scale.voxel_size == pytest.approx(0.025)
    assert millimetres.scale.voxel_size == pytest.approx(25.0)
    assert relative_rotation_error(metres.transform, millimetres.transform) < 1e-3
    assert np.allclose(metres.transform[:3, 3] * 1000.0, millimetres.transform[:3, 3], atol=1e-3)
    assert relative_rotation_error(metres.transform, truth) < 3.0
    # the default search's flags judge both, from evidence measured in voxels: the same verdict in either unit
    flag = runtime.calibration.flag_for(metres.quality)
    assert flag in runtime.calibration.flags and runtime.calibration.flag_for(millimetres.quality) == flag
    assert metres.registered and metres.confidence >= flag.threshold
    assert millimetres.registered and millimetres.confidence == pytest.approx(metres.confidence, abs=1e-3)


def test_the_bunny_registers_without_any_option(runtime):
    src, tgt, truth = load_example("bunny")
    result = runtime.register(src, tgt)
    assert result.scale.strategy.startswith("auto") and result.scale.voxel_size < 0.01
    assert relative_rotation_error(result.transform, truth) < 5.0
    assert relative_translation_error(result.transform, truth) < 0.005  # 5 mm on a 15 cm object
    assert result.registered


def test_a_cloud_too_small_for_the_model_gets_a_clear_error(runtime):
    src, tgt, _ = load_example("synth_room")
    with pytest.raises(InvalidPointCloudError, match="at least 100"):
        runtime.register(src[:50], tgt)
    # enough points to pass validation, but a 5 cm blob against a room: at the scale that suits
    # the room it is a handful of superpoints, at any scale that suits it the room overflows
    blob = np.random.default_rng(0).normal(scale=0.02, size=(200, 3))
    with pytest.raises(ScaleError, match="no scale suits"):
        runtime.register(blob, tgt)


def test_a_wrong_first_hypothesis_is_overturned_by_verification(runtime):
    # a real bunny pair on which the single chain returns an answer upside down
    src, tgt, truth = load_example("bunny_flip")
    single = runtime.register(src, tgt, RegistrationOptions(hypotheses=1))
    assert relative_rotation_error(single.transform, truth) > 90.0
    assert not single.registered  # a confident wrong answer is what `registered` exists to prevent
    result = runtime.register(src, tgt)
    first = result.search.candidates[0]
    assert np.allclose(first.chain.transform, single.transform)  # the same chain comes first
    assert first.score < runtime.calibration.accept_threshold  # so the search went on
    assert result.search.chosen != 0 and result.search.best.rotation_index != 0
    assert relative_rotation_error(result.transform, truth) < 5.0
    # the verification that ranks candidates prefers the right one; the flag's `confidence` is not
    # compared: the boosted free-space flag, fitted on room-scale pairs, scores this object pair's
    # right answer low too (free-space violations of 0.14-0.20; docs/RESULTS.md, session 18)
    assert result.search.best.score > first.score


def test_a_cloud_above_the_superpoint_cap_is_registered_within_the_memory_bound(tmp_path):
    # The room pair blown up 7x (a 20 m space in metres, about 500k points a cloud): at 2.5 cm it
    # has several times the bundle's 1200 superpoints. Run in a fresh process, so its peak memory
    # is the registration's own.
    script = tmp_path / "large.py"
    script.write_text(
        "import json, resource, sys\n"
        "import numpy as np\n"
        "from amr.runtime.runtime import Runtime\n"
        "from amr.geometry import relative_rotation_error\n"
        f"folder = {str(EXAMPLES / 'synth_room')!r}\n"
        "src, tgt = np.load(folder + '/source.npy'), np.load(folder + '/target.npy')\n"
        "truth = np.loadtxt(folder + '/T_target_source.txt')\n"
        "rng = np.random.default_rng(0)\n"
        "def big(points):\n"
        "    dense = np.repeat(points, 36, axis=0) + rng.normal(scale=0.004, size=(len(points) * 36, 3))\n"
        "    return dense * 7.0\n"
        "src, tgt = big(src), big(tgt)\n"
        "truth[:3, 3] *= 7.0\n"
        "runtime = Runtime.load()\n"
        "result = runtime.register(src, tgt)\n"
        "print(json.dumps({'points': len(src), 'strategy': result.scale.strategy, 'superpoints': "
        "list(result.scale.superpoints), 'rre': relative_rotation_error(result.transform, truth), "
        "'peak_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))\n"
    )
    import json
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["points"] > 400_000
    assert report["strategy"] in ("auto-fitted", "auto-units") and max(report["superpoints"]) <= 1200
    assert report["rre"] < 5.0
    assert report["peak_mb"] < 2048


def test_the_verdict_reaches_the_cli_json_and_the_batch_summary(tmp_path):
    import json
    import shutil

    from amr.batch import run_batch
    from amr.cli import main

    folder = EXAMPLES / "bunny_flip"
    out = tmp_path / "result.json"
    assert main(["register", str(folder / "source.npy"), str(folder / "target.npy"), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    truth = np.loadtxt(folder / "T_target_source.txt")
    assert isinstance(result["registered"], bool) and 0.0 <= result["confidence"] <= 1.0
    assert result["hypotheses"]["chosen"] != 0 and result["scale"]["strategy"].startswith("auto")
    assert relative_rotation_error(np.array(result["transform"]), truth) < 5.0
    single = tmp_path / "single.json"
    assert main(["register", str(folder / "source.npy"), str(folder / "target.npy"), "--hypotheses", "1",
                 "--out", str(single)]) == 0
    assert json.loads(single.read_text())["registered"] is False

    # a folder of three bunny scans: bun045 -> bun000 registers, top3 -> bun090 does not in one chain
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(EXAMPLES / "bunny" / "source.npy", scans / "a_bun045.npy")
    shutil.copy(EXAMPLES / "bunny" / "target.npy", scans / "b_bun000.npy")
    shutil.copy(folder / "source.npy", scans / "c_top3.npy")
    shutil.copy(folder / "target.npy", scans / "d_bun090.npy")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a_bun045.npy b_bun000.npy\nc_top3.npy d_bun090.npy\n")
    summary = run_batch(scans, tmp_path / "batch.jsonl", pairs=pairs, options=RegistrationOptions(hypotheses=1))
    assert summary.done == 2 and summary.registered == 1
    assert summary.not_registered_pairs == ["c_top3.npy->d_bun090.npy"]
    assert summary.scale["strategy"].startswith("auto")
    records = {json.loads(line)["id"]: json.loads(line) for line in (tmp_path / "batch.jsonl").read_text().splitlines()}
    assert records["a_bun045.npy->b_bun000.npy"]["registered"] is True
    again = run_batch(scans, tmp_path / "batch2.jsonl", pairs=pairs)
    assert again.done == 2 and again.registered + again.not_registered == 2
    records = [json.loads(line) for line in (tmp_path / "batch2.jsonl").read_text().splitlines()]
    record = [r for r in records if r["id"] == "c_top3.npy->d_bun090.npy"][0]
    assert record["hypotheses"]["chosen"] != 0
    assert relative_rotation_error(np.array(record["transform"]), truth) < 5.0
    # the report's threshold line is that of the flag that judged the default searches' results
    from amr.batch.report import registered_threshold
    from amr.runtime.verification import Calibration

    calibration = Calibration.load(DEFAULT_BUNDLE / "calibration.json")
    judged = {calibration.flag_for({k: v for k, v in r["quality"].items() if v is not None}) for r in records}
    assert judged <= set(calibration.flags)
    line = registered_threshold(DEFAULT_BUNDLE, records)
    assert line == (judged.pop().threshold if len(judged) == 1 else None)


def test_the_shipped_pairs_overlap_and_early_stop_are_pinned(runtime):
    """Pinned on the committed pairs, so a change to the anchors, the overlap radius or the stopping
    rule shows: the steps move 0.63 and then 0.05 deg; the shipped 1 deg tolerance stops after the
    first, the 0.25 deg one of before after the second."""
    import dataclasses

    from amr.runtime.chain import run_chain

    src, tgt, _ = load_example("synth_room")
    result = runtime.register(src, tgt, RegistrationOptions(hypotheses=1))
    assert result.quality["estimated_overlap"] == pytest.approx(0.626, abs=0.015)
    assert runtime.manifest.chain.stop_rotation_deg == 1.0
    assert len(result.chain.steps) - 1 == 1 and result.chain.stopped_early
    bunny = runtime.register(*load_example("bunny")[:2], RegistrationOptions(hypotheses=1))
    assert bunny.quality["estimated_overlap"] == pytest.approx(0.900, abs=0.015)
    encoded = [runtime.encode(points, result.scale.voxel_size) for points in (src, tgt)]
    schedule = runtime.manifest.schedule(5)
    before = dataclasses.replace(runtime.manifest.chain, stop_rotation_deg=0.25, stop_translation=0.01)
    chain = run_chain(runtime.networks, before, *encoded, schedule)
    moves = [step.moved_rotation_deg for step in chain.steps[1:]]
    assert len(moves) == 2 and moves[0] > 0.25 > moves[1]
    assert moves[0] == result.chain.steps[1].moved_rotation_deg < 1.0  # the same first step
    # a tolerance between the two measured movements stops at the same step; one below both runs on
    for tolerance, steps in ((0.5 * (moves[0] + moves[1]), 2), (0.5 * moves[1], None)):
        config = dataclasses.replace(before, stop_rotation_deg=tolerance)
        chain = run_chain(runtime.networks, config, *encoded, schedule)
        if steps is not None:
            assert len(chain.steps) - 1 == steps
        else:
            assert len(chain.steps) - 1 > 2
