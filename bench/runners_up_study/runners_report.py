"""What the LGR runners-up add at the screen level, against the exhaustive records' oracle."""
import json
import sys

sys.path.insert(0, "bench")
from fit_verification import _records

recs = {r["id"]: r for r in _records([f"runs/s13/verif_{s}_val_{k}.jsonl" for s in ("lomatch", "lo_extra") for k in (0, 1)])}
rows = [json.loads(line) for line in open(sys.argv[1])]
n = len(rows)
oracle = top_screen = any_rank = {}
stats = {"pairs": n, "oracle12": 0, "screen_top_right": 0, "runner_right": 0, "runner_right_no_oracle": 0,
         "runner_near_no_oracle": 0, "runner_right_no_screen": 0}
for row in rows:
    rec = recs[row["id"]]
    orc = any(c["label"] for c in rec["candidates"])
    top = any(x["rmse"] < 0.2 for x in row["rows"] if x["rank"] == 0)
    run = any(x["rmse"] < 0.2 for x in row["rows"] if x["rank"] > 0)
    near = any(x["rmse"] < 0.5 for x in row["rows"] if x["rank"] > 0)
    stats["oracle12"] += orc
    stats["screen_top_right"] += top
    stats["runner_right"] += run
    stats["runner_right_no_oracle"] += run and not orc
    stats["runner_near_no_oracle"] += near and not orc
    stats["runner_right_no_screen"] += run and not top
for r in range(1, 4):
    stats[f"no_oracle_right_at_rank_le{r}"] = sum(
        (not any(c["label"] for c in recs[row["id"]]["candidates"])) and any(x["rmse"] < 0.2 for x in row["rows"] if 0 < x["rank"] <= r)
        for row in rows)
print(json.dumps(stats, indent=1))
