#!/usr/bin/env bash
# Resumes (or starts) the base-network training run in the background-friendly way:
#   nohup bash scripts/train_base.sh [HOURS] > runs/base/nohup.log 2>&1 &
# It trains on the pair sets in DATA (default: data/synth/train and, when it exists, the
# low-overlap set data/synth/train_lo, as one) for HOURS of wall time (default 1), validates on
# data/benchmarks/synth-match/val, checkpoints every 5 minutes into runs/base/,
# and copies the checkpoint to export/checkpoints/base/latest.pt for committing
# (RUN and CKPT in the environment override both places).
# Build the data first: `amr synth --out data/synth/train --split train --pairs 1200 --seed 0`,
# `amr synth --out data/synth/train_lo --split train --pairs 1500 --seed 1 --min-overlap 0.1
# --max-overlap 0.4` and `amr synth --benchmark all --out data/benchmarks`.
set -euo pipefail
cd "$(dirname "$0")/.."
HOURS=${1:-1}
shift || true  # the rest goes to `amr train base` (for example --optim learning_rate=1e-3)
RUN=${RUN:-runs/base}
CKPT=${CKPT:-export/checkpoints/base/latest.pt}
if [ -z "${DATA:-}" ]; then
    DATA=data/synth/train
    [ -d data/synth/train_lo ] && DATA="$DATA data/synth/train_lo"
fi
mkdir -p "$RUN" "$(dirname "$CKPT")"
resume=()
if [ -f "$RUN/latest.pt" ]; then
    resume=(--resume "$RUN/latest.pt")
elif [ -f "$CKPT" ]; then
    resume=(--resume "$CKPT")
fi
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
.venv/bin/amr train base --config export/configs/base_cpu.json --data $DATA \
    --val data/benchmarks/synth-match/val --out "$RUN" --max-hours "$HOURS" "${resume[@]}" "$@"
cp "$RUN/latest.pt" "$CKPT"
# The checkpoint carries the whole history across resumed sessions; keep a readable copy.
.venv/bin/python -c "
import json, sys, torch
state = torch.load('$CKPT', map_location='cpu', weights_only=False)
with open('$(dirname "$CKPT")/log.jsonl', 'w') as f:
    f.writelines(json.dumps(r) + '\\n' for r in state['history'])
"
