"""Session 19, issue 16: ten figures of the returned chain tried beside the eleven and the
search's five (session 18's lead), on session 18's 1300 validation results (set A of
flag_chain_features.py), out of fold by scene, each alone and all together. Validation only.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_chain_candidates.py
"""
import glob
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.geometry.metrics import relative_rotation_error  # noqa: E402

NAMES = ("estimated overlap", "steps run", "stopped early", "turned frame", "runner-up", "chain turn",
         "chain shift", "last step's turn", "last step's shift", "hypotheses tried")


def moved(a, b) -> tuple[float, float]:
    a, b = np.asarray(a), np.asarray(b)
    return relative_rotation_error(a, b), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def chain_figures(row) -> list[float]:
    info, search = row["info"], row["info"]["hypotheses"]
    steps = info["step_transforms"]
    whole = moved(steps[0], steps[-1])
    last = moved(steps[-2], steps[-1]) if len(steps) > 1 else (0.0, 0.0)
    return [info["estimated_overlap"] or 0.0, info["steps_run"], float(info["stopped_early"]),
            float(search["chosen_rotation_index"] > 0), float(search["chosen_alternative"]), *whole, *last,
            float(search["tried"])]


results = fv.returned_results(sorted(glob.glob("runs/s18/val_eval/*.json")))
figures, right, groups = fv.flag_arrays(results)
evidence = fv.search_arrays(results, fv.FreeSpace(None))[:, :5]  # session 18's five
extra = np.array([chain_figures(row) for _, row in results], dtype=float)
viewed = np.all(np.isfinite(figures), axis=1)


def score(name: str, features: np.ndarray) -> None:
    f, y, g = features[viewed], right[viewed], groups[viewed]
    held = fv.boosted_out_of_fold(f, y, g)
    chosen = held >= fv.registered_threshold(held, y)
    print(f"{name}: precision {y[chosen].mean():.4f}, recall {chosen[y].mean():.4f} ({len(y)} results)", flush=True)


base = np.c_[figures, evidence]
score("eleven figures + the search's five", base)
for k, name in enumerate(NAMES):
    score(f"  + {name}", np.c_[base, extra[:, k]])
score("  + all ten", np.c_[base, extra])
