#!/bin/sh
mkdir -p ${OUT:-runs/speed_study}
# $1: name, $2: bundle
for s in data/benchmarks/synth-match/val data/benchmarks/synth-lomatch/val data/synth/val_lo_extra; do
  n=$(echo $s | tr '/' '_')
  OMP_NUM_THREADS=1 .venv/bin/amr eval --method amr-onnx-5 --option bundle=$2 --pairs $s --out ${OUT:-runs/speed_study}/$1_$n.json
done
touch ${OUT:-runs/speed_study}/$1.done
