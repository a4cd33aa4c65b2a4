"""Session 18, issue 16: does a `registered` flag fitted on more validation pairs, drawn as
synth-lomatch-xl is drawn, reach 98% precision at a higher recall? Validation only, then one
measurement on the test runs.

The rows are what the shipped search returns (`amr eval` rows with their verification features):
the 500 validation pairs of earlier sessions plus 800 fresh ones (data/synth/val_lo_xl, val split,
scene seed 1103, 10-30% overlap: synth-lomatch-xl's recipe on validation scenes). The models, each
with its probabilities out of fold by scene (10 folds) and the threshold rule of
bench/fit_verification.py (`registered_threshold`) on them:
- shipped: session 17's flag, the calibration's logistic `flag` (fitted in session 8 on 500 of
  these rows; on val_lo_xl it has never seen them), against its `registered_threshold`;
- logistic: the same seven features, refitted;
- stacked: the logistic stacked with the free-space checks (fit_verification's `_stacked`) where
  both clouds have a viewpoint, the logistic elsewhere;
- boosted: fit_verification's boosted flag (`fit-flag-boosted`: gradient boosting over all eleven
  features) where both clouds have a viewpoint, the shipped flag elsewhere.
A second check fits on the 500 old rows only and scores the 800 new ones: a held-out set of
synth-lomatch-xl's kind, as the test split is.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_xl_val.py VAL_RUNS_DIR [TEST_RUN ...]

TEST_RUN: `amr eval --out` files of the test splits with the same code and bundle; each model,
fitted on all validation rows with its out-of-fold threshold, is scored on them once.
"""
import glob
import json
import sys
from pathlib import Path

import numpy as np
from sklearn.model_selection import GroupKFold

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.runtime.verification import CHECK_FEATURES, FEATURE_NAMES, FREE_SPACE_FEATURES, Calibration  # noqa: E402

calibration = Calibration.load(Path("models/indoor/calibration.json"))


def load(paths):
    """fit_verification.eval_rows, plus each row's set and RRE (deg), in the same order."""
    results = fv.returned_results(paths)
    x, y, groups = fv.flag_arrays(results)
    rre = [row["rre_deg"] for _, row in results]
    return x, y, groups, np.array([g.split("|")[0] for g in groups]), np.array(rre)


def as_dict(x):
    return {name: float(v) for name, v in zip(FEATURE_NAMES, x, strict=True) if np.isfinite(v)}


class Shipped:
    def fit(self, x, y):
        return self

    def predict(self, x):  # session 17's flag: the calibration's logistic flag (it had no free-space one)
        return np.array([calibration.flag.probability(as_dict(v)) for v in x])


class Logistic:
    def fit(self, x, y):
        rows = [{"features": as_dict(v), "label": bool(label)} for v, label in zip(x, y, strict=True)]
        self.model, _ = fv._logistic(rows, "features", quiet=True)
        return self

    def predict(self, x):
        return np.array([self.model.probability(as_dict(v)) for v in x])


class Stacked(Logistic):
    def fit(self, x, y):
        super().fit(x, y)
        has = np.all(np.isfinite(x[:, len(CHECK_FEATURES):]), axis=1)
        rows = [{"features": as_dict(v), "label": bool(label)} for v, label in zip(x[has], y[has], strict=True)]
        self.stacked, _ = fv._stacked(self.model, rows, "features", quiet=True)
        return self

    def predict(self, x):
        return np.array([(self.stacked if all(n in as_dict(v) for n in FREE_SPACE_FEATURES) else self.model)
                         .probability(as_dict(v)) for v in x])


class Boosted:
    """Gradient boosting over all eleven features where both clouds have a viewpoint (the rows it
    is fitted on), the shipped logistic elsewhere (turned sources; 0-1% of these rows)."""

    def fit(self, x, y):
        has = np.all(np.isfinite(x), axis=1)
        self.model = fv.boosted_flag(x[has], y[has])
        return self

    def predict(self, x):
        has = np.all(np.isfinite(x), axis=1)
        p = Shipped().predict(x)
        if has.any():
            p[has] = self.model.predict_proba(x[has])[:, 1]
        return p


MODELS = {"shipped": Shipped, "logistic": Logistic, "stacked": Stacked, "boosted": Boosted}


def scored(p, y, threshold, rre=None):
    flag = p >= threshold
    out = {"precision": round(float(y[flag].mean()), 4) if flag.any() else None,
           "recall": round(float(flag[y].mean()), 4), "registered": int(flag.sum()), "wrong_registered": int((flag & ~y).sum())}
    if rre is not None:
        out["registered_over_15deg"] = int((flag & (rre > 15)).sum())
    return out


def best_recall(p, y, target=fv.TARGET_PRECISION):
    """The recall at the best threshold with `target` precision (the curve's envelope: flatters)."""
    order = np.argsort(-p)
    hits = np.cumsum(y[order])
    precise = np.flatnonzero(hits / np.arange(1, len(p) + 1) >= target)
    return round(float(hits[precise[-1]] / y.sum()), 4) if len(precise) else 0.0


def main():
    val_paths = sorted(glob.glob(f"{sys.argv[1]}/*.json"))
    x, y, groups, sets, _ = load(val_paths)
    new = np.array(["val_lo_xl" in s for s in sets])
    print(f"validation: {len(y)} results, {y.mean():.1%} right, {new.sum()} of them val_lo_xl "
          f"({y[new].mean():.1%} right); {np.isfinite(x[:, -1]).sum()} with free-space checks")
    thresholds = {}
    for name, make in MODELS.items():
        held = np.zeros(len(y))
        for train, test in GroupKFold(10).split(x, y, groups):
            held[test] = make().fit(x[train], y[train]).predict(x[test])
        threshold = fv.registered_threshold(held, y) if name != "shipped" else calibration.registered_threshold
        thresholds[name] = threshold
        result = {"model": name, "out_of_fold_all": {**scored(held, y, threshold), "threshold": round(threshold, 4),
                                                     "best_recall_at_98": best_recall(held, y)}}
        if not new.any():
            print(json.dumps(result))
            continue
        old_fit = make().fit(x[~new], y[~new])
        old_held = np.zeros((~new).sum())
        for train, test in GroupKFold(10).split(x[~new], y[~new], groups[~new]):
            old_held[test] = make().fit(x[~new][train], y[~new][train]).predict(x[~new][test])
        old_threshold = fv.registered_threshold(old_held, y[~new]) if name != "shipped" else calibration.registered_threshold
        on_new = old_fit.predict(x[new])
        result["fit_on_old_500_scored_on_val_lo_xl"] = {**scored(on_new, y[new], old_threshold),
                                                        "threshold": round(old_threshold, 4),
                                                        "best_recall_at_98": best_recall(on_new, y[new])}
        print(json.dumps(result))
    for path in sys.argv[2:]:
        tx, ty, _, _, trre = load([path])
        for name, make in MODELS.items():
            p = make().fit(x, y).predict(tx)
            print(json.dumps({"test": path, "model": name, **scored(p, ty, thresholds[name], trre)}))


if __name__ == "__main__":
    main()
