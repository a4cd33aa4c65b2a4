"""The pairs a calibration searches past the first chain, from exhaustive records: those whose
first candidate scores under its accept threshold. Writes [[pair set, pair id], ...] for
`fit_verification.py collect --ids`.

    python bench/runners_up_study/searched.py CALIBRATION CACHE OUT.json RECORDS...
"""
import json
import sys
from pathlib import Path

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.runtime.runtime import Runtime  # noqa: E402
from amr.runtime.verification import Calibration  # noqa: E402

calibration = Calibration.load(Path(sys.argv[1]))
records = fv._with_free_space(fv._records(sys.argv[4:]), Runtime.load("models/indoor"), Path(sys.argv[2]))
searched = [(r["set"], r["id"]) for r in records
            if calibration.candidate_score(r["candidates"][0]["features"]) < calibration.accept_threshold]
Path(sys.argv[3]).write_text(json.dumps(searched))
print(f"{len(searched)} of {len(records)} pairs searched")
