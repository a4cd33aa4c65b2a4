"""What the hypothesis search and the calibrated flag achieve, from `amr eval --out` runs of
amr-onnx-K (one or more parts of the same runs, merged):

    python bench/hypotheses_report.py --runs runs/s8/eval/lomatch_*.json [--plot docs/img/reliability.png]

Per run group: RR of the returned result (the primary family), of the first candidate alone
(the single chain of before the search: the caller's prior or the base's, refined), the time
ratio of the whole search to that first chain with its encoding (both timed in the same run, on
the same pairs), the oracle over the candidates
that were refined (any of them right, RMSE < 0.2 m scaled by the run's threshold scale) and over
the screened priors, the chains and seconds per pair, and `registered`'s precision and recall
(and how many pairs came back registered while more than 15 degrees off). --plot draws the
reliability diagram of `confidence` over all the runs given.

--calibration FILE recomputes `confidence` and `registered` of each returned result from its
recorded verification features with that calibration (the shipped one by default), exactly as the
runtime computes them, so runs made before the flag model was refitted report the shipped flag;
the transforms do not depend on it as long as the search models (verdict, screen) are unchanged.
--recorded keeps the flags the runs recorded instead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from amr.evaluation.methods import DEFAULT_VOXEL
from amr.geometry import grid_subsample, registration_rmse
from amr.io.pairsets import load_pair_set
from amr.runtime.verification import FREE_SPACE_FEATURES


def _merge(paths: list[Path]) -> dict[tuple, dict]:
    groups: dict[tuple, dict] = {}
    for path in paths:
        run = json.loads(path.read_text())
        options = dict(run["options"])
        options.pop("part", None)
        key = (run["method"], run["pairs"], json.dumps(options, sort_keys=True))
        group = groups.setdefault(key, {"run": run, "rows": []})
        group["rows"].extend(run["rows"])
    return groups


def _reflag(group: dict, calibration) -> None:
    """Recomputes each row's confidence and registered with `calibration`, from its recorded
    figures and, for the flags that read them, the search's evidence and the structure figures
    (fit_verification computes them as the runtime does)."""
    evidence = None
    if calibration is not None and (calibration.uses_search_evidence or calibration.uses_structure):
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from fit_verification import FreeSpace

        evidence = FreeSpace(None)
    for row in group["rows"]:
        info = row.get("info") or {}
        search = info.get("hypotheses")
        if calibration is None or not search:
            continue
        features = dict(search["candidates"][search["chosen"]]["features"])
        # the free-space checks of the result, where the run's runtime computed them (its quality)
        features.update({k: info[k] for k in FREE_SPACE_FEATURES if info.get(k) is not None})
        if evidence is not None and calibration.uses_search_evidence:
            features.update(evidence.search_evidence(group["run"], row) or {})
        if evidence is not None and calibration.uses_structure:
            features.update(evidence.structure(group["run"], row))
        info["confidence"], info["registered"] = calibration.registered(features)
    if evidence is not None:
        evidence.save_structures()


def report(group: dict) -> dict:
    run, rows = group["run"], group["rows"]
    primary = run["summary"]["primary"]
    scale = run["options"]["threshold_scale"]
    pairs = {p.id: p for p in load_pair_set(run["pairs"]).pairs}
    voxel = run["options"]["voxel_size"] or DEFAULT_VOXEL
    stats = {"pairs": len(rows), "rr": 0, "first_rr": 0, "oracle_refined": 0, "oracle_screened": 0, "chains": 0, "seconds": [],
             "first_seconds": [], "registered": 0, "registered_right": 0, "right": 0, "registered_over_15deg": 0}
    for row in rows:
        right = bool(row["success"][primary])
        stats["rr"] += right
        stats["seconds"].append(row["time_s"])
        info = row.get("info") or {}
        # what the single chain of before costs on this pair: scale, encoding and the first chain
        stats["first_seconds"].append(info.get("time_encode_s", 0.0) + info.get("time_hypotheses_first_s", 0.0))
        registered = info.get("registered")
        stats["right"] += right
        if registered:
            stats["registered"] += 1
            stats["registered_right"] += right
            stats["registered_over_15deg"] += bool(row["rre_deg"] is None or row["rre_deg"] > 15.0)
        search = info.get("hypotheses") or {}
        candidates = search.get("candidates") or []
        stats["chains"] += sum(c["refined"] for c in candidates)
        pair = pairs[row["id"]]
        if not candidates:
            stats["oracle_refined"] += right
            stats["oracle_screened"] += right
            stats["first_rr"] += right
            continue
        # the eval's rotated source folds into the truth: recover it from the row's own error
        truth = np.array(row["_truth"])
        sampled = grid_subsample(_source_of_row(row, pair, run), voxel)
        limit = 0.2 * scale
        refined = [c["transform"] for c in candidates if c["refined"]]
        screened = [c["transform"] if c["screen_transform"] is None else c["screen_transform"] for c in candidates]
        stats["first_rr"] += _right(sampled, candidates[0]["transform"], truth, limit)
        stats["oracle_refined"] += any(_right(sampled, t, truth, limit) for t in refined)
        stats["oracle_screened"] += any(_right(sampled, t, truth, limit) for t in screened)
    seconds = np.array(stats.pop("seconds"))
    first_seconds = np.array(stats.pop("first_seconds"))
    n = stats["pairs"]
    precision = stats["registered_right"] / stats["registered"] if stats["registered"] else float("nan")
    recall = stats["registered_right"] / stats["right"] if stats["right"] else float("nan")
    return {"method": run["method"], "pairs_set": run["pairs"], "rotation": run["options"]["random_rotation_deg"],
            "extra": run["options"]["extra"], "n": n, "rr": stats["rr"] / n, "first_rr": stats["first_rr"] / n,
            "oracle_refined": stats["oracle_refined"] / n, "oracle_screened": stats["oracle_screened"] / n,
            "chains_per_pair": stats["chains"] / n, "mean_s": float(seconds.mean()),
            "median_s": float(np.median(seconds)), "p90_s": float(np.percentile(seconds, 90)),
            "first_chain_mean_s": float(first_seconds.mean()), "time_ratio": float(seconds.mean() / first_seconds.mean()),
            "registered": stats["registered"], "precision": precision, "recall": recall,
            "registered_over_15deg": stats["registered_over_15deg"]}


def _rotation_of(run: dict, index: int) -> np.ndarray | None:
    from amr.geometry import random_rotation

    degrees = run["options"]["random_rotation_deg"]
    if not degrees:
        return None
    return random_rotation(np.random.default_rng([run["options"]["seed"], index]), degrees)


def _source_of_row(row: dict, pair, run: dict) -> np.ndarray:
    from amr.evaluation.runner import rotate_source

    src = pair.load_source()
    rotation = _rotation_of(run, row["_index"])
    return src if rotation is None else rotate_source(src, pair.T_target_source, rotation)[0]


def _right(sampled: np.ndarray, transform, truth: np.ndarray, limit: float) -> bool:
    return transform is not None and registration_rmse(sampled, np.array(transform), truth) < limit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", type=Path, required=True)
    parser.add_argument("--plot", type=Path)
    parser.add_argument("--calibration", type=Path, default=Path("models/indoor/calibration.json"))
    parser.add_argument("--recorded", action="store_true", help="keep the recorded registered / confidence")
    args = parser.parse_args()
    from amr.runtime.verification import Calibration

    calibration = None if args.recorded else Calibration.load(args.calibration)
    groups = _merge(args.runs)
    for group in groups.values():
        _reflag(group, calibration)
    confidences, outcomes = [], []
    for group in groups.values():
        run = group["run"]
        pair_ids = [p.id for p in load_pair_set(run["pairs"]).pairs]
        position = {pid: i for i, pid in enumerate(pair_ids)}
        pairs = {p.id: p for p in load_pair_set(run["pairs"]).pairs}
        for row in group["rows"]:
            row["_index"] = position[row["id"]]
            pair = pairs[row["id"]]
            rotation = _rotation_of(run, row["_index"])
            if rotation is None:
                row["_truth"] = pair.T_target_source.tolist()
            else:
                from amr.evaluation.runner import rotate_source

                row["_truth"] = rotate_source(pair.load_source(), pair.T_target_source, rotation)[1].tolist()
            info = row.get("info") or {}
            if info.get("confidence") is not None:
                confidences.append(info["confidence"])
                outcomes.append(bool(row["success"][run["summary"]["primary"]]))
        print(json.dumps(report(group)))
    if args.plot and confidences:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        confidences, outcomes = np.array(confidences), np.array(outcomes)
        edges = np.linspace(0, 1, 11)
        bins = np.clip(np.digitize(confidences, edges) - 1, 0, 9)
        centres, rates, counts = [], [], []
        for b in range(10):
            mask = bins == b
            if mask.any():
                centres.append(confidences[mask].mean())
                rates.append(outcomes[mask].mean())
                counts.append(int(mask.sum()))
        fig, ax = plt.subplots(figsize=(4.5, 4.5))
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
        ax.plot(centres, rates, "o-", label="measured")
        for x, y, c in zip(centres, rates, counts, strict=True):
            ax.annotate(str(c), (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7)
        ax.set_xlabel("confidence (mean in bin)")
        ax.set_ylabel("share registered (RMSE < 0.2 m)")
        ax.set_title(f"Reliability of `confidence`, {len(confidences)} pairs")
        ax.legend(loc="upper left")
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
