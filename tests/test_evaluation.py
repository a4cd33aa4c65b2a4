import json

import numpy as np
import pytest
from conftest import REPO_ROOT

from amr.cli import main
from amr.evaluation.methods import MethodOptions, MethodResult, available_methods, build_method
from amr.evaluation.report import summarise, summary_line
from amr.evaluation.runner import evaluate_pair_set, rotate_source
from amr.geometry import DEFAULT_FAMILIES, apply, random_rotation
from amr.io.pairsets import load_pair_set

FIXTURES = REPO_ROOT / "tests" / "fixtures"
EXAMPLE = REPO_ROOT / "examples" / "bunny"
FAMILY_NAMES = [f.name for f in DEFAULT_FAMILIES]


def oracle(pair_set, offsets):
    """A method that answers the ground truth times a known offset per pair, so every score is predictable."""
    answers = iter(pair.T_target_source @ offset for pair, offset in zip(pair_set.pairs, offsets, strict=True))

    def run(src, tgt):
        return MethodResult(next(answers), {"calls": 1})

    return run


def test_scores_follow_the_errors_of_the_estimates():
    pair_set = load_pair_set(FIXTURES / "threedmatch_tiny")
    small = np.eye(4)
    small[:3, 3] = [0.05, 0.0, 0.0]  # 5 cm off: a success everywhere
    big = np.eye(4)
    big[:3, 3] = [0.0, 0.5, 0.0]  # 50 cm off: fails every family but KITTI's
    offsets = [small, big, np.eye(4)][: len(pair_set.pairs)]
    rows = evaluate_pair_set(pair_set, oracle(pair_set, offsets), MethodOptions(voxel_size=0.025))
    assert [round(r.rte, 6) for r in rows] == [0.05, 0.5, 0.0][: len(rows)]
    assert rows[0].success == {"3dmatch_rmse": True, "rre15_rte0.3": True, "kitti_rre5_rte2": True}
    assert rows[1].success == {"3dmatch_rmse": False, "rre15_rte0.3": False, "kitti_rre5_rte2": True}
    summary = summarise(rows, FAMILY_NAMES, "3dmatch_rmse")
    assert summary.family("3dmatch_rmse").recall == pytest.approx(2 / 3)
    assert summary.family("kitti_rre5_rte2").recall == 1.0
    assert summary.family("3dmatch_rmse").rte_median == pytest.approx(0.025)
    # the fixture's stored overlaps (gt_overlap.log) land in their bins
    assert sum(n for _, n, _ in summary.overlap_bins) == len(rows)
    assert summary_line(summary).startswith("RR=0.6667 ")


def test_a_failing_method_becomes_a_failed_row():
    pair_set = load_pair_set(FIXTURES / "threedmatch_tiny")

    def broken(src, tgt):
        raise RuntimeError("no correspondences")

    rows = evaluate_pair_set(pair_set, broken, MethodOptions())
    assert all(r.error == "RuntimeError: no correspondences" and not any(r.success.values()) for r in rows)
    summary = summarise(rows, FAMILY_NAMES, "3dmatch_rmse")
    assert summary.num_errors == len(rows) and summary.family("3dmatch_rmse").recall == 0.0


def test_rotate_source_keeps_the_ground_truth_consistent(rng):
    src = rng.normal(size=(50, 3))
    gt = np.eye(4)
    gt[:3, 3] = [1.0, 2.0, 3.0]
    rotated, new_gt = rotate_source(src, gt, random_rotation(rng))
    assert np.allclose(apply(new_gt, rotated), apply(gt, src))


def test_repeated_yaw_starts_turn_each_source_about_z_by_its_own_angle():
    pair_set = load_pair_set(FIXTURES / "threedmatch_tiny")
    pair = pair_set.pairs[0]
    original = pair.load_source()
    seen = []

    def recorder(src, tgt):
        seen.append(src)
        return MethodResult(np.eye(4), {})

    subset = type(pair_set)(pair_set.name, pair_set.root, pair_set.kind, [pair])
    rows = evaluate_pair_set(subset, recorder, MethodOptions(voxel_size=0.025), random_rotation_deg=180,
                             rotation_axis="up", repeats=4)
    assert [r.id for r in rows] == [f"{pair.id}#{k}" for k in range(4)]
    yaws = []
    for received, row in zip(seen, rows, strict=True):
        a, b = original - original.mean(axis=0), received - received.mean(axis=0)
        u, _, vt = np.linalg.svd(b.T @ a)
        rotation = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
        assert np.allclose(rotation[2], [0, 0, 1], atol=1e-6)  # z stays up: a turn about z alone
        yaws.append(np.degrees(np.arctan2(rotation[1, 0], rotation[0, 0])))
        # the ground truth moved with the source: the identity's error is that of truth @ turn^-1
        moved_truth = pair.T_target_source[:3, :3] @ rotation.T
        expected = np.degrees(np.arccos(np.clip((np.trace(moved_truth) - 1) / 2, -1, 1)))
        assert row.rre_deg == pytest.approx(expected, abs=1e-4)
    assert len({round(y, 3) for y in yaws}) == 4 and max(abs(y) for y in yaws) <= 180
    # one start keeps the seeds of the runs before --repeat
    once = evaluate_pair_set(subset, recorder, MethodOptions(voxel_size=0.025), random_rotation_deg=180)
    again = evaluate_pair_set(subset, recorder, MethodOptions(voxel_size=0.025), random_rotation_deg=180, repeats=1)
    assert once[0].id == pair.id and once[0].rre_deg == again[0].rre_deg


def test_registry_lists_and_builds_methods():
    methods = available_methods()
    assert {"identity", "fpfh-ransac-icp", "fgr-icp", "fpfh-ransac"} <= set(methods)
    with pytest.raises(KeyError, match="known"):
        build_method("no-such-method", MethodOptions())
    with pytest.raises(ValueError, match="unknown options"):
        build_method("fpfh-ransac-icp", MethodOptions(extra={"bogus": 1}))


def test_amr_eval_on_the_example_pair_with_the_real_baseline(tmp_path, capsys):
    out = tmp_path / "results.json"
    code = main(["eval", "--method", "fpfh-ransac-icp", "--pairs", str(EXAMPLE), "--voxel-size", "0.002",
                 "--threshold-scale", "0.08", "--random-rotation", "180", "--out", str(out), "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1].startswith("RR=1.0000 ") and "n=1" in printed[-1]
    report = json.loads(out.read_text())
    row = report["rows"][0]
    assert row["success"]["3dmatch_rmse"] and row["rre_deg"] < 2.0 and row["rte"] < 0.004
    assert report["summary"]["families"][0]["name"] == "3dmatch_rmse"


def test_amr_eval_reports_bad_input_cleanly(tmp_path, capsys):
    assert main(["eval", "--method", "identity", "--pairs", str(tmp_path)]) == 2
    assert "error" in capsys.readouterr().err


def test_amr_register_writes_the_transform(tmp_path):
    out = tmp_path / "result.json"
    code = main(["register", str(EXAMPLE / "source.npy"), str(EXAMPLE / "target.npy"), "--voxel-size", "0.002",
                 "--method", "fpfh-ransac-icp", "--gt", str(EXAMPLE / "T_target_source.txt"), "--out", str(out)])
    assert code == 0
    result = json.loads(out.read_text())
    assert np.array(result["transform"]).shape == (4, 4)
    assert result["error_vs_gt"]["rre_deg"] < 1.0 and result["error_vs_gt"]["rte"] < 0.002


def test_amr_register_refuses_a_bad_file(tmp_path, capsys):
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full((10, 3), np.nan))
    assert main(["register", str(bad), str(EXAMPLE / "target.npy")]) == 2
    assert "NaN" in capsys.readouterr().err


def test_amr_eval_out_keeps_the_rows_of_a_run_that_stops(tmp_path, monkeypatch):
    import amr.cli as cli
    import amr.evaluation.runner as runner

    pair_set = load_pair_set(FIXTURES / "threedmatch_tiny")
    assert len(pair_set.pairs) >= 2
    real_evaluate_pair, calls = runner.evaluate_pair, []

    def stop_at_the_last_pair(pair, *args):
        calls.append(pair.id)
        if len(calls) == len(pair_set.pairs):
            raise KeyboardInterrupt  # the run is stopped while the last pair is under way
        return real_evaluate_pair(pair, *args)

    monkeypatch.setattr(cli, "EVAL_REPORT_EVERY", 1)
    monkeypatch.setattr(runner, "evaluate_pair", stop_at_the_last_pair)
    out = tmp_path / "partial.json"
    # an interrupt ends the command with 130 and one line, and what finished is on disk
    assert main(["eval", "--method", "identity", "--pairs", str(FIXTURES / "threedmatch_tiny"), "--out", str(out),
                 "--quiet"]) == 130
    partial = json.loads(out.read_text())
    assert partial["complete"] is False
    assert [row["id"] for row in partial["rows"]] == calls[:-1]
    assert partial["summary"]["num_pairs"] == len(calls) - 1

    monkeypatch.setattr(runner, "evaluate_pair", real_evaluate_pair)
    assert main(["eval", "--method", "identity", "--pairs", str(FIXTURES / "threedmatch_tiny"), "--out", str(out),
                 "--quiet"]) == 0
    finished = json.loads(out.read_text())
    assert finished["complete"] is True and len(finished["rows"]) == len(pair_set.pairs)
    assert not list(tmp_path.glob("*.tmp"))
