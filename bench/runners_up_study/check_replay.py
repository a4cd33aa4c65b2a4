"""The replay is the runtime: the transform `amr eval` returned on each pair against the one the
replay of the records chooses with the same calibration (records: session 13's exhaustive ones,
replaced by `collect --policy` records where there are).

    python bench/runners_up_study/check_replay.py CALIBRATION EVAL_JSON CACHE RECORDS...

CACHE: the records' free-space checks (as fit_verification.py's --cache; made when missing).
"""
import json
import sys

import numpy as np

sys.path.insert(0, "bench")
from pathlib import Path  # noqa: E402

import fit_verification as fv  # noqa: E402

from amr.runtime.runtime import Runtime  # noqa: E402
from amr.runtime.verification import Calibration  # noqa: E402

calibration = Calibration.load(Path(sys.argv[1]))
run = json.loads(Path(sys.argv[2]).read_text())
records = fv._with_free_space(fv._records(sys.argv[4:]), Runtime.load("models/indoor"), Path(sys.argv[3]))
records = [r for r in records if r["set"] == run["pairs"]]
_, returned = fv.replay(records, calibration, *fv.search_policy(calibration))
chosen = {r["id"]: np.array(c["transform"]) for r, c in zip(records, returned, strict=True)}
gaps = [float(np.abs(np.array(row["transform"]) - chosen[row["id"]]).max()) for row in run["rows"]]
print(f"{len(gaps)} pairs; largest transform difference {max(gaps):.2e}; differ by > 1e-4 on {sum(g > 1e-4 for g in gaps)}")
