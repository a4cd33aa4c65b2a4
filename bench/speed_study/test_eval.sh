#!/bin/sh
mkdir -p ${OUT:-runs/speed_study}
# part $1 (0 or 1) of 2: the 1000 low-overlap test pairs, synth-match test and synth-lomatch test turned
# up to 180 deg, with bundle $2, name $3
B=$2; N=$3; P=$1
OMP_NUM_THREADS=1 .venv/bin/amr eval --quiet --method amr-onnx-5 --option bundle=$B --pairs data/benchmarks/synth-lomatch/test --part $P/2 --out ${OUT:-runs/speed_study}/${N}_lomatch_$P.json
OMP_NUM_THREADS=1 .venv/bin/amr eval --quiet --method amr-onnx-5 --option bundle=$B --pairs data/benchmarks/synth-lomatch-xl/test --part $P/2 --out ${OUT:-runs/speed_study}/${N}_xl_$P.json
OMP_NUM_THREADS=1 .venv/bin/amr eval --quiet --method amr-onnx-5 --option bundle=$B --pairs data/benchmarks/synth-match/test --part $P/2 --out ${OUT:-runs/speed_study}/${N}_match_$P.json
OMP_NUM_THREADS=1 .venv/bin/amr eval --quiet --method amr-onnx-5 --option bundle=$B --pairs data/benchmarks/synth-lomatch/test --random-rotation 180 --part $P/2 --out ${OUT:-runs/speed_study}/${N}_lomatch_rot_$P.json
touch ${OUT:-runs/speed_study}/${N}_$P.done
