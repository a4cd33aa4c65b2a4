"""Session 19, issue 16: does the runtime give, pair by pair, the confidence the fitting tool
computes for the same result? Reads an `amr eval --out` run of the new bundle (which records the
search's evidence and the confidence) and a run of the same search on the same pairs made before
(which records neither), recomputes the confidence of the older rows the way `fit_verification
report` does (free-space checks re-encoded, the evidence from the summary and the source, since
session 21 the structure figures from the pair prepared at the recorded voxel), and prints the
largest differences.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/flag_runtime_check.py \
        --new runs/s19/check_new.json --old runs/s18/val_eval/data_synth_val_lo_xl_0.json
"""
import argparse
import json
import sys

import numpy as np

sys.path.insert(0, "bench")
import fit_verification as fv  # noqa: E402

from amr.runtime.runtime import Runtime  # noqa: E402
from amr.runtime.verification import CHECK_FEATURES, SEARCH_FEATURES  # noqa: E402

parser = argparse.ArgumentParser()
parser.add_argument("--new", required=True)
parser.add_argument("--old", required=True)
parser.add_argument("--bundle", default="models/indoor")
args = parser.parse_args()
runtime = Runtime.load(args.bundle)
free_space = fv.FreeSpace(runtime)
new, old = json.loads(open(args.new).read()), json.loads(open(args.old).read())
older = {row["id"]: row for row in old["rows"]}
confidence_gaps, evidence_gaps, structure_gaps, transform_gaps, verdicts_differ, compared = [], [], [], [], 0, 0
for row in new["rows"]:
    before = older.get(row["id"])
    if before is None or row.get("transform") is None:
        continue
    compared += 1
    transform_gaps.append(float(np.abs(np.array(row["transform"]) - np.array(before["transform"])).max()))
    info = before["info"]
    features = {name: info[name] for name in CHECK_FEATURES}
    checks = free_space.features(old["pairs"], before["id"], before["transform"])
    evidence = free_space.search_evidence(old, before)
    structure = free_space.structure(old, before) if runtime.calibration.uses_structure else {}
    confidence, registered = runtime.calibration.registered({**features, **(checks or {}), **(evidence or {}),
                                                             **structure})
    confidence_gaps.append(abs(confidence - row["info"]["confidence"]))
    evidence_gaps.append(max(abs(evidence[n] - row["info"][n]) for n in SEARCH_FEATURES))
    structure_gaps += [abs(structure[n] - row["info"][n]) for n in structure]
    verdicts_differ += registered != row["info"]["registered"]
print(json.dumps({"pairs": compared, "largest_transform_difference": max(transform_gaps),
                  "largest_confidence_difference": max(confidence_gaps),
                  "largest_evidence_difference": max(evidence_gaps),
                  "largest_structure_difference": max(structure_gaps, default=None),
                  "verdicts_that_differ": verdicts_differ}))
