"""Does the runtime's default search (an `amr eval --out` run) return what the replay of the
exhaustive records picks? Same pairs, same calibration.

    python bench/free_space_study/check_replay.py CALIBRATION RUN.json CACHE RECORDS...
"""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fit_verification as fv  # noqa: E402

from amr.runtime.runtime import Runtime  # noqa: E402
from amr.runtime.verification import Calibration  # noqa: E402

calibration = Calibration.load(Path(sys.argv[1]))
run = json.loads(Path(sys.argv[2]).read_text())
records = fv._with_free_space(fv._records(sys.argv[4:]), Runtime.load("models/indoor"), Path(sys.argv[3]))
_, returned = fv.replay(records, calibration, *fv.search_policy(calibration))
chosen = {r["id"]: c for r, c in zip(records, returned, strict=True)}
primary = run["summary"]["primary"]
same = differ = right_run = right_replay = 0
for row in run["rows"]:
    candidate = chosen[row["id"]]
    difference = float(np.abs(np.array(row["transform"]) - np.array(candidate["transform"])).max())
    same += difference < 1e-4
    differ += difference >= 1e-4
    right_run += row["success"][primary]
    right_replay += candidate["label"]
    if difference >= 1e-4:
        print(row["id"], "largest difference", difference, row["success"][primary], candidate["label"])
print("same", same, "differ", differ, "right through the runtime", right_run, "in the replay", right_replay)
