"""Session 19, issue 16: which evidence beside the eleven figures lifts the boosted flag, chosen on
one validation set and confirmed on another. Variants: the eleven figures; with the search's
evidence (SEARCH_FEATURES but the last, as the runtime computes them); and with how far the
returned chain's steps moved its prior too (the rotation between its first step's estimate and its result, and the
source centroid's shift in voxels). For each: out of fold by scene on set A (where the features were
picked, session 18's 1300 results), fitted on A and scored on set B at A's threshold, and out of
fold on A and B together. Validation only.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_chain_features.py \
        --a runs/s18/val_eval/*.json --b runs/s19/val_eval/data_synth_val_lo_xl2_*.json
"""
import argparse
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.geometry.metrics import relative_rotation_error  # noqa: E402


def chain_moves(results, free_space) -> np.ndarray:
    """(R, 2): the returned chain's turn (deg) and its shift of the source centroid (voxels)
    from its first step's estimate to its result."""
    rows = []
    for run, row in results:
        info = row["info"]
        first, last = np.asarray(info["step_transforms"][0]), np.asarray(info["step_transforms"][-1])
        src, _ = free_space.clouds(run["pairs"], row["id"], run["options"].get("random_rotation_deg"),
                                   run["options"].get("seed", 0))
        centre = np.asarray(src, dtype=np.float64).mean(axis=0)
        shift = np.linalg.norm((first[:3, :3] - last[:3, :3]) @ centre + first[:3, 3] - last[:3, 3])
        rows.append([relative_rotation_error(first, last), shift / info["scale"]["voxel_size"]])
    return np.array(rows)


def variants(paths):
    results = fv.returned_results(paths)
    free_space = fv.FreeSpace(None)
    x, y, groups = fv.flag_arrays(results)
    evidence = fv.search_arrays(results, free_space)
    moves = chain_moves(results, free_space)
    viewed = np.all(np.isfinite(x), axis=1)
    # SEARCH_FEATURES ends with the chain's turn (chain_turn_deg, the first column of moves)
    table = {"eleven figures": x, "+ search evidence": np.c_[x, evidence[:, :-1]],
             "+ search evidence + chain turn": np.c_[x, evidence],
             "+ search evidence + chain turn and shift": np.c_[x, evidence, moves[:, 1:]]}
    return {k: (v[viewed], y[viewed], groups[viewed]) for k, v in table.items()}


def out_of_fold(f, y, g):
    held = fv.boosted_out_of_fold(f, y, g)
    threshold = fv.registered_threshold(held, y)
    chosen = held >= threshold
    return threshold, y[chosen].mean(), chosen[y].mean()


parser = argparse.ArgumentParser()
parser.add_argument("--a", nargs="+", required=True)
parser.add_argument("--b", nargs="+", required=True)
args = parser.parse_args()
set_a, set_b = variants(args.a), variants(args.b)
for name in set_a:
    (fa, ya, ga), (fb, yb, gb) = set_a[name], set_b[name]
    threshold, precision, recall = out_of_fold(fa, ya, ga)
    flagged = fv.boosted_flag(fa, ya).predict_proba(fb)[:, 1] >= threshold
    _, both_p, both_r = out_of_fold(np.r_[fa, fb], np.r_[ya, yb], np.r_[ga, gb])
    print(f"{name}: A out of fold {precision:.4f} / {recall:.4f} ({len(ya)}); fitted on A, on B "
          f"{yb[flagged].mean():.4f} / {flagged[yb].mean():.4f} ({len(yb)}); A and B out of fold "
          f"{both_p:.4f} / {both_r:.4f}", flush=True)
