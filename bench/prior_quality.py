"""How good the base model's priors are on the pairs the step models train on, against a test split.

    .venv/bin/python bench/prior_quality.py \\
        --set train=data/synth/train:runs/cache/<base sha16>/priors_train_<key>.json \\
        --set test=data/benchmarks/synth-lomatch/test:runs/eval/s6/base_lomatch.json [--limit 400] [--step K]

A step model learns what to do with a prior from the priors it trains on. These are the base
model's own estimates on the training pairs (`amr train steps` caches them as
runs/cache/<base sha16>/priors_<pair-set key>.json); if the base was trained on those pairs too,
they are far better than the priors it hands the chain on new scans, and the step models learn to
trust a prior more than they should. This prints, per pair set, the RR of the priors (RMSE < 0.2 m
at the evaluation voxel, as `amr eval`), how many are within 5 deg of the truth, 5-45, 45-90 and
further off, and the RR per overlap bin. A priors file is either such a cache (pair id -> 4x4) or
an `amr eval --out` JSON: for a chain method its prior (step 0) or, with --step K, its estimate
after step K (the last one run if it stopped earlier); else each row's transform.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from amr.evaluation.runner import score_estimate
from amr.geometry import grid_subsample
from amr.geometry.metrics import DEFAULT_FAMILIES
from amr.io.pairsets import load_pair_set

OVERLAP_BINS = (0.1, 0.2, 0.3, 0.5, 0.9)


ROTATION_BINS_DEG = (0.0, 5.0, 45.0, 90.0, 180.1)


def load_priors(path: Path, step: int = 0) -> dict[str, np.ndarray]:
    """Pair id -> (4, 4) prior in data units, from a prior cache or an `amr eval --out` file (the
    chain's estimate after `step`, clamped to the steps it ran)."""
    data = json.loads(path.read_text())
    if "rows" not in data:
        return {pair_id: np.asarray(T, dtype=np.float64) for pair_id, T in data.items()}
    priors = {}
    for row in data["rows"]:
        steps = (row.get("info") or {}).get("step_transforms")
        if not row.get("error"):
            priors[row["id"]] = np.asarray(steps[min(step, len(steps) - 1)] if steps else row["transform"],
                                           dtype=np.float64)
    return priors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", action="append", required=True, metavar="LABEL=PAIRS:PRIORS",
                        help="a pair set and a priors file on it (repeatable)")
    parser.add_argument("--limit", type=int, help="only the first N pairs of each set that have a prior")
    parser.add_argument("--step", type=int, default=0, help="chain step of an amr eval file (default 0, the prior)")
    parser.add_argument("--voxel", type=float, default=0.025, help="evaluation voxel in metres (default 0.025)")
    args = parser.parse_args()
    primary = DEFAULT_FAMILIES[0]
    bins = list(itertools.pairwise(OVERLAP_BINS))
    rotation_bins = list(itertools.pairwise(ROTATION_BINS_DEG))
    print("| pairs | n | RR | RRE < 5 / 5-45 / 45-90 / > 90 deg |" + "".join(f" {lo:.0%}-{hi:.0%} |" for lo, hi in bins))
    print("|---|---|---|---|" + "---|" * len(bins))
    for spec in args.set:
        label, _, rest = spec.partition("=")
        pairs_path, _, priors_path = rest.partition(":")
        pair_set, priors = load_pair_set(Path(pairs_path)), load_priors(Path(priors_path), args.step)
        pairs = [p for p in pair_set.pairs if p.id in priors][: args.limit]
        if not pairs:
            raise SystemExit(f"{priors_path} has no prior for a pair of {pairs_path}")
        success, rotation_error, overlap = [], [], []
        for pair in pairs:
            src_sampled = grid_subsample(pair.load_source(), args.voxel)
            rre, _, _, ok = score_estimate(priors[pair.id], pair.T_target_source, src_sampled, [primary])
            success.append(ok[primary.name])
            rotation_error.append(rre)
            overlap.append(pair.overlap)
        success, overlap, rotation_error = np.array(success), np.array(overlap), np.array(rotation_error)
        cells = []
        for lo, hi in bins:
            in_bin = (overlap >= lo) & (overlap < hi)
            cells.append(f" {success[in_bin].mean():.1%} (n={in_bin.sum()}) |" if in_bin.any() else " - |")
        counts = " / ".join(str(int(np.sum((rotation_error >= lo) & (rotation_error < hi)))) for lo, hi in rotation_bins)
        print(f"| {label} | {len(pairs)} | {success.mean():.1%} | {counts} |" + "".join(cells))


if __name__ == "__main__":
    main()
