"""`amr batch` on a real tiny bundle: planning, one backbone run per scan, resumable results,
failures recorded per pair, the process pool, the merged cloud and the command line."""

import json
import shutil

import numpy as np
import pytest
from conftest import write_sliding_scans

from amr.batch import PlannedPair, chain_to_first_frame, discover_scans, plan_pairs, run_batch
from amr.batch.cache import encoding_cache_folder
from amr.cli import main
from amr.geometry import invert, random_transform
from amr.io import read_point_cloud
from amr.runtime.runtime import RegistrationOptions

pytest.importorskip("onnx")

NUM_SCANS = 5
OPTIONS = RegistrationOptions(steps=1)  # one step keeps the module fast; the chain is the same code


@pytest.fixture(scope="module")
def tiny_bundle(shared_tiny_bundle):
    return shared_tiny_bundle


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory):
    """Five overlapping crops of one 1.5 m room, sliding along x, each moved by its own pose."""
    return write_sliding_scans(tmp_path_factory.mktemp("scans"), seed=7, count=NUM_SCANS)


def read_lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def scan_names():
    return [f"scan_{i:02d}.npy" for i in range(NUM_SCANS)]


def test_scans_are_found_by_extension_in_name_order_and_pairs_planned(tmp_path):
    for name in ("b.npy", "a.ply", "c.TXT", "notes.md"):
        (tmp_path / name).write_text("")
    (tmp_path / "sub.ply").mkdir()
    assert [p.name for p in discover_scans(tmp_path)] == ["a.ply", "b.npy", "c.TXT"]
    names = ["a.ply", "b.npy", "c.TXT"]
    assert [p.id for p in plan_pairs(names, "consecutive")] == ["a.ply->b.npy", "b.npy->c.TXT"]
    assert [(p.source, p.target) for p in plan_pairs(names, "all")] == [
        ("a.ply", "b.npy"), ("a.ply", "c.TXT"), ("b.npy", "c.TXT")]

    listed = tmp_path / "pairs.txt"
    listed.write_text("a.ply c.TXT\n# a comment\n\n  b.npy a.ply   # backwards is fine\n")
    assert plan_pairs(names, listed) == [PlannedPair("a.ply", "c.TXT"), PlannedPair("b.npy", "a.ply")]
    for text, message in (("a.ply d.npy\n", "line 1: no scan named d.npy"),
                          ("a.ply\n", "line 1: expected `source target`"),
                          ("a.ply b.npy c.TXT\n", "expected `source target`"),
                          ("a.ply a.ply\n", "onto itself"),
                          ("a.ply b.npy\nb.npy c.TXT\na.ply b.npy\n", "line 3: the pair a.ply b.npy is listed twice"),
                          ("# nothing\n", "lists no pairs")):
        listed.write_text(text)
        with pytest.raises(ValueError, match=message):
            plan_pairs(names, listed)
    with pytest.raises(FileNotFoundError, match="no such pair list"):
        plan_pairs(names, tmp_path / "missing.txt")
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    (lonely / "only.npy").write_text("")
    with pytest.raises(ValueError, match="at least 2"):
        discover_scans(lonely)


def test_the_chain_brings_every_scan_into_the_first_frame_and_stops_at_a_failed_pair():
    rng = np.random.default_rng(3)
    names = ["s0", "s1", "s2", "s3"]
    poses = [random_transform(rng, 90, 2.0) for _ in names]  # scan frame -> world
    records = {PlannedPair(a, b).id: {"transform": (invert(poses[i + 1]) @ poses[i]).tolist()}
               for i, (a, b) in enumerate(zip(names, names[1:], strict=False))}
    to_first, broken = chain_to_first_frame(names, records)
    assert broken == []
    for pose, transform in zip(poses, to_first, strict=True):
        assert np.allclose(transform, invert(poses[0]) @ pose, atol=1e-9)
    records["s1->s2"] = {"error": {"code": "invalid_point_cloud", "message": "NaN"}}
    to_first, broken = chain_to_first_frame(names, records)
    assert len(to_first) == 2 and broken == ["s2", "s3"]


def test_consecutive_batch_encodes_each_scan_once_and_writes_the_merged_cloud(tiny_bundle, scan_dir, tmp_path):
    out, merged = tmp_path / "results.jsonl", tmp_path / "merged.ply"
    summary = run_batch(scan_dir, out, "consecutive", tiny_bundle.dir, OPTIONS, merged=merged)
    assert (summary.scans, summary.pairs, summary.done, summary.failed, summary.skipped) == (5, 4, 4, 0, 0)
    assert summary.backbone_runs == NUM_SCANS and summary.pairs_per_second > 0
    lines = read_lines(out)
    names = scan_names()
    assert sorted(r["id"] for r in lines) == [f"{a}->{b}" for a, b in zip(names, names[1:], strict=False)]
    for record in lines:
        transform = np.array(record["transform"])
        assert transform.shape == (4, 4) and np.allclose(transform[3], [0, 0, 0, 1])
        assert np.allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-6)
        assert len(record["steps"]) == 2 and "inlier_ratio" in record["quality"]
        assert {"load_s", "chain_s", "total_s"} <= set(record["timings"])
    assert len(list(encoding_cache_folder(out).glob("*.npz"))) == NUM_SCANS

    cloud = read_point_cloud(merged)
    assert summary.merged == {"path": str(merged), "scans": NUM_SCANS, "points": len(cloud), "skipped_scans": []}
    assert len(cloud) > len(np.load(scan_dir / "scan_00.npy")) / 10


def test_all_pairs_run_the_backbone_once_per_scan_not_twice_per_pair(tiny_bundle, scan_dir, tmp_path):
    out = tmp_path / "all.jsonl"
    summary = run_batch(scan_dir, out, "all", tiny_bundle.dir, OPTIONS)
    assert (summary.pairs, summary.done, summary.backbone_runs) == (10, 10, NUM_SCANS)
    assert len(read_lines(out)) == 10


class Interrupt(Exception):
    pass


def test_an_interrupted_batch_resumes_without_redoing_or_losing_a_pair(tiny_bundle, scan_dir, tmp_path):
    out = tmp_path / "results.jsonl"
    all_ids = {pair.id for pair in plan_pairs(scan_names(), "all")}

    def stop_after_two(record):
        if len(out.read_text().splitlines()) == 2:
            raise Interrupt

    with pytest.raises(Interrupt):
        run_batch(scan_dir, out, "all", tiny_bundle.dir, OPTIONS, on_result=stop_after_two)
    first_lines = out.read_text().splitlines()
    assert len(first_lines) == 2

    summary = run_batch(scan_dir, out, "all", tiny_bundle.dir, OPTIONS)
    assert (summary.skipped, summary.done, summary.failed) == (2, 8, 0)
    assert summary.backbone_runs == 0 and summary.encodings_reused == NUM_SCANS  # phase 1 had finished
    lines = out.read_text().splitlines()
    assert lines[:2] == first_lines
    assert len(lines) == 10 and {json.loads(line)["id"] for line in lines} == all_ids

    # a run killed while writing its last line: that pair is redone, the others are kept
    cut = out.read_text()
    cut_id = json.loads(lines[-1])["id"]
    out.write_text(cut[: len(cut) - len(lines[-1]) // 2 - 1])
    summary = run_batch(scan_dir, out, "all", tiny_bundle.dir, OPTIONS)
    assert (summary.skipped, summary.done, summary.backbone_runs) == (9, 1, 0)
    records = read_lines(out)
    assert len(records) == 10 and {r["id"] for r in records} == all_ids and records[-1]["id"] == cut_id
    assert out.read_text().splitlines()[:9] == lines[:9]


def test_bad_scans_fail_their_pairs_and_the_others_complete(tiny_bundle, scan_dir, tmp_path):
    folder = tmp_path / "scans"
    shutil.copytree(scan_dir, folder)
    good = np.load(folder / "scan_02.npy")
    corrupt = good.copy()
    corrupt[::50] = np.nan
    np.save(folder / "scan_02.npy", corrupt)
    (folder / "scan_04.npy").unlink()
    (folder / "scan_04.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\ngarbage")
    out, merged = tmp_path / "results.jsonl", tmp_path / "merged.ply"

    summary = run_batch(folder, out, "consecutive", tiny_bundle.dir, OPTIONS, merged=merged)
    assert (summary.done, summary.failed, summary.backbone_runs) == (1, 3, 3)
    assert set(summary.failed_scans) == {"scan_02.npy", "scan_04.ply"}
    by_id = {r["id"]: r for r in read_lines(out)}
    assert len(by_id) == 4 and "error" not in by_id["scan_00.npy->scan_01.npy"]
    for pair_id in ("scan_01.npy->scan_02.npy", "scan_02.npy->scan_03.npy"):
        assert by_id[pair_id]["error"]["code"] == "invalid_point_cloud"
        assert "NaN" in by_id[pair_id]["error"]["message"]
    assert by_id["scan_03.npy->scan_04.ply"]["error"]["code"] == "decode_error"
    assert summary.merged["scans"] == 2
    assert summary.merged["skipped_scans"] == ["scan_02.npy", "scan_03.npy", "scan_04.ply"]
    assert len(read_point_cloud(merged)) == summary.merged["points"]

    # errors are finished pairs: a plain rerun leaves them; retry_errors runs them again
    again = run_batch(folder, out, "consecutive", tiny_bundle.dir, OPTIONS)
    assert (again.skipped, again.done, again.failed, again.backbone_runs) == (4, 0, 0, 0)
    np.save(folder / "scan_02.npy", good)
    retried = run_batch(folder, out, "consecutive", tiny_bundle.dir, OPTIONS, retry_errors=True)
    # only the repaired scan goes through the backbone: the garbage PLY fails before it, again
    assert (retried.skipped, retried.done, retried.failed, retried.backbone_runs) == (1, 2, 1, 1)
    by_id = {r["id"]: r for r in read_lines(out)}
    assert len(read_lines(out)) == 4 and [i for i, r in by_id.items() if "error" in r] == ["scan_03.npy->scan_04.ply"]


def test_the_process_pool_gives_the_serial_transforms(tiny_bundle, scan_dir, tmp_path):
    transforms = {}
    for workers in (1, 2):
        out = tmp_path / f"workers{workers}.jsonl"
        summary = run_batch(scan_dir, out, "consecutive", tiny_bundle.dir, OPTIONS, workers=workers)
        assert (summary.done, summary.backbone_runs) == (4, NUM_SCANS)
        transforms[workers] = {r["id"]: np.array(r["transform"]) for r in read_lines(out)}
    assert transforms[1].keys() == transforms[2].keys()
    for pair_id, transform in transforms[1].items():
        assert np.allclose(transform, transforms[2][pair_id], atol=1e-9)


def test_a_dask_local_cluster_gives_the_process_pools_edges(tiny_bundle, scan_dir, tmp_path):
    pytest.importorskip("distributed")
    from amr.batch import DaskExecutor

    pooled = run_batch(scan_dir, tmp_path / "pool.jsonl", "all", tiny_bundle.dir, OPTIONS, workers=2)
    executor = DaskExecutor("local:2")
    try:
        dask = run_batch(scan_dir, tmp_path / "dask.jsonl", "all", tiny_bundle.dir, OPTIONS, executor=executor)
        assert (dask.done, dask.backbone_runs, dask.failed) == (pooled.done, NUM_SCANS, 0)
        # resuming works the same: only this process writes the results file
        again = run_batch(scan_dir, tmp_path / "dask.jsonl", "all", tiny_bundle.dir, OPTIONS, executor=executor)
        assert (again.skipped, again.done) == (pooled.done, 0)
    finally:
        executor.close()
    by_pool = {r["id"]: np.array(r["transform"]) for r in read_lines(tmp_path / "pool.jsonl")}
    by_dask = {r["id"]: np.array(r["transform"]) for r in read_lines(tmp_path / "dask.jsonl")}
    assert by_pool.keys() == by_dask.keys() and len(by_dask) == NUM_SCANS * (NUM_SCANS - 1) // 2
    assert all(np.allclose(by_pool[k], by_dask[k], atol=1e-9) for k in by_pool)


def test_the_command_line(tiny_bundle, scan_dir, tmp_path, capsys, monkeypatch):
    listed = tmp_path / "pairs.txt"
    listed.write_text("scan_00.npy scan_02.npy\nscan_03.npy scan_01.npy\n")
    out = tmp_path / "listed.jsonl"
    assert main(["batch", str(scan_dir), "--out", str(out), "--pairs", str(listed), "--bundle", str(tiny_bundle.dir),
                 "--workers", "1", "--steps", "0"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert (summary["pairs"], summary["done"], summary["backbone_runs"]) == (2, 2, 4)
    assert "\r" not in captured.err and "register" not in captured.err  # not a terminal: no progress bar
    assert [r["id"] for r in read_lines(out)] == ["scan_00.npy->scan_02.npy", "scan_03.npy->scan_01.npy"]
    assert all(len(r["steps"]) == 1 for r in read_lines(out))
    # on a terminal the phases show tqdm bars
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main(["batch", str(scan_dir), "--out", str(tmp_path / "tty.jsonl"), "--pairs", str(listed), "--bundle",
                 str(tiny_bundle.dir), "--workers", "1", "--steps", "0"]) == 0
    err = capsys.readouterr().err
    assert "encode" in err and "register" in err and "2/2" in err
    monkeypatch.undo()

    assert main(["batch", str(scan_dir), "--out", str(out), "--bundle", str(tmp_path / "no-bundle"),
                 "--quiet"]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert main(["batch", str(scan_dir), "--out", str(out), "--bundle", str(tiny_bundle.dir), "--pairs", "all",
                 "--merged", str(tmp_path / "m.ply"), "--quiet"]) == 2
    assert "consecutive" in capsys.readouterr().err


@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM", "SIGINT"])
def test_workers_do_not_outlive_a_killed_or_interrupted_batch(tiny_bundle, scan_dir, tmp_path, how):
    import os
    import signal
    import subprocess
    import sys
    import time

    import psutil

    out = tmp_path / "killed.jsonl"
    batch = subprocess.Popen([sys.executable, "-m", "amr.cli", "batch", str(scan_dir), "--out", str(out),
                              "--pairs", "all", "--bundle", str(tiny_bundle.dir), "--workers", "2", "--quiet",
                              "--hypotheses", "24"],  # enough work that the batch is still running when hit
                             stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                             # a shell starts background jobs with SIGINT ignored, and Python keeps that
                             # (no KeyboardInterrupt); give the batch a terminal's disposition
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    parent = psutil.Process(batch.pid)
    deadline = time.monotonic() + 60
    workers = []
    while len(workers) < 2:  # the pool's two workers, loaded and at work
        assert time.monotonic() < deadline, "the workers did not start"
        workers = [p for p in parent.children(recursive=True) if "spawn_main" in " ".join(p.cmdline())]
        time.sleep(0.2)
    time.sleep(1.0)
    batch.send_signal(getattr(signal, how))
    _, stderr = batch.communicate(timeout=60)
    gone, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, f"{len(alive)} workers outlived the batch after {how}"
    if how == "SIGINT":
        assert batch.returncode == 130 and "interrupted" in stderr and "Traceback" not in stderr
    # the rerun finishes the folder: every planned pair exactly once, whatever the kill left
    summary = run_batch(scan_dir, out, "all", tiny_bundle.dir, OPTIONS, workers=1)
    ids = [record["id"] for record in read_lines(out)]
    assert len(ids) == len(set(ids)) == summary.pairs == NUM_SCANS * (NUM_SCANS - 1) // 2


def test_the_encoding_cache_is_portable_arrays_that_register_as_the_original(tiny_bundle, scan_dir, tmp_path):
    import zipfile

    from amr.runtime.encodings import encoding_bytes, load_encoding
    from amr.runtime.runtime import Runtime

    runtime = Runtime.load(tiny_bundle.dir)
    clouds = [runtime.encode(read_point_cloud(scan_dir / f"scan_0{i}.npy"), 0.025, f"scan {i}") for i in (0, 1)]
    paths = []
    for i, cloud in enumerate(clouds):
        paths.append(tmp_path / f"scan_{i}.npz")
        paths[-1].write_bytes(encoding_bytes(cloud))
        assert all(name.endswith(".npy") for name in zipfile.ZipFile(paths[-1]).namelist())  # arrays, no pickle
    loaded = [load_encoding(path) for path in paths]
    for original, copy in zip(clouds, loaded, strict=True):
        for name in ("points_f", "points_c", "feats_c", "feats_f"):
            assert np.array_equal(getattr(original, name), getattr(copy, name))
        assert all(np.array_equal(a, b) for a, b in zip(original.pyramid.points, copy.pyramid.points, strict=True))
    options = RegistrationOptions(steps=1, hypotheses=4)  # the search re-encodes turned copies from the pyramid
    direct = runtime.register_encoded(clouds[0], clouds[1], options)
    cached = runtime.register_encoded(loaded[0], loaded[1], options)
    assert np.array_equal(direct.transform, cached.transform)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    from amr.errors import InputError

    with pytest.raises(InputError, match="delete it to re-encode"):
        load_encoding(tmp_path / "bad.npz")
