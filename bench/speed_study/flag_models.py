"""Session 16, issue 16: would a non-linear model over the flag's features lift `registered`'s
recall? On what the shipped search returns on the 500 validation pairs (session 15's `amr eval`
rows, `runs/s15/val_eval/stop1_data_*.json`), each model's probabilities out of fold by scene
(10 folds), and the recall at the best threshold with 98% precision among them. Validation only.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_models.py [RUNS_GLOB]
"""
import glob
import json
import sys

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import GroupKFold

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

pattern = sys.argv[1] if len(sys.argv) > 1 else "runs/s15/val_eval/stop1_data_*.json"
rows = [(r["info"], bool(r["success"]["3dmatch_rmse"]), fv.scene_of(r["id"]))
        for path in sorted(glob.glob(pattern)) for r in json.load(open(path))["rows"]]
features = np.nan_to_num(np.array([[info[k] for k in fv.CHECK_FEATURES] for info, _, _ in rows], dtype=float))
right = np.array([label for _, label, _ in rows])
scenes = np.array([scene for _, _, scene in rows])
print(f"{len(rows)} validation results, {right.mean():.1%} right; features {', '.join(fv.CHECK_FEATURES)}")


def recall_at_precision(probabilities: np.ndarray, target: float = 0.98) -> float:
    order = np.argsort(-probabilities)
    true_positives = np.cumsum(right[order])
    precise = np.flatnonzero(true_positives / np.arange(1, len(order) + 1) >= target)
    return float(true_positives[precise[-1]] / right.sum()) if len(precise) else 0.0


models = {
    "logistic (as shipped)": lambda: LogisticRegression(max_iter=2000),
    "gradient boosting, depth 2": lambda: HistGradientBoostingClassifier(max_depth=2, max_iter=100, learning_rate=0.05),
    "gradient boosting, depth 3": lambda: HistGradientBoostingClassifier(max_depth=3, max_iter=200, learning_rate=0.05),
}
for name, make in models.items():
    held_out = np.zeros(len(rows))
    for train, test in GroupKFold(10).split(features, right, scenes):
        mean, scale = features[train].mean(0), features[train].std(0) + 1e-9
        model = make().fit((features[train] - mean) / scale, right[train])
        held_out[test] = model.predict_proba((features[test] - mean) / scale)[:, 1]
    print(f"{name}: recall {recall_at_precision(held_out):.1%} at 98% precision, scenes held out")
