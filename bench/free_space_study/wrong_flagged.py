"""The synth-lomatch-xl results a free-space flag registers while more than 15 degrees off, one
line each, and the median figures of the right registered ones.

    python bench/free_space_study/wrong_flagged.py [CALIBRATION]   # default runs/s13/cal/calibration_st.json
"""

import glob
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fit_verification as fv  # noqa: E402

from amr.geometry.metrics import relative_rotation_error  # noqa: E402
from amr.io.pairsets import load_pair_set  # noqa: E402
from amr.runtime.runtime import Runtime  # noqa: E402
from amr.runtime.verification import Calibration  # noqa: E402

calibration = Calibration.load(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/s13/cal/calibration_st.json"))
records = fv._with_free_space(fv._records(sorted(glob.glob("runs/s13/test_xl_?.jsonl"))), Runtime.load("models/indoor"),
                              Path("runs/s13/fs_cache_test.jsonl"))
truth = {p.id: p.T_target_source for p in load_pair_set("data/benchmarks/synth-lomatch-xl/test").pairs}
_, returned = fv.replay(records, calibration, *fv.search_policy(calibration))
right = []
for record, candidate in zip(records, returned, strict=True):
    f = candidate["features"]
    confidence, registered = calibration.registered(f)
    rre = relative_rotation_error(np.array(candidate["transform"]), truth[record["id"]])
    if registered and rre > 15:
        print(f"{record['id']} RRE {rre:.0f} confidence {confidence:.2f} overlap {f['overlap_src']:.2f} "
              f"{f['overlap_tgt']:.2f} seen {f['seen_src']:.2f} {f['seen_tgt']:.2f} free space "
              f"{f['free_space_src']:.2f} {f['free_space_tgt']:.2f} true overlap {record['overlap']:.2f}")
    if registered and candidate["label"] and "seen_src" in f:
        right.append([f["overlap_src"], f["seen_src"], f["free_space_src"]])
overlap, seen, free = np.median(right, axis=0)
print(f"right and registered, medians: overlap {overlap:.2f}, seen {seen:.2f}, free space {free:.3f}")
