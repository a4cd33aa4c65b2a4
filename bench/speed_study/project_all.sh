#!/bin/sh
# Session 16: the heads of the other three bundles projected onto their code basis. $1: the folder
# of session 15's bundles (git archive 22a5d6a models | tar -x -C /tmp/s15all: /tmp/s15all/models);
# $2: where the new bundles go. Indoor ones fit on the indoor validation sets, outdoor on synth-kitti's.
set -e
SRC=${1:?session 15 models folder}; OUT=${2:-runs/s16}
IN="data/synth/val_lo_extra data/benchmarks/synth-match/val data/benchmarks/synth-lomatch/val"
for b in indoor-amr indoor-peal; do
  OMP_NUM_THREADS=1 .venv/bin/python bench/project_structure_codes.py --bundle $SRC/$b --out $OUT/$b-codes --fit-pairs $IN
done
OMP_NUM_THREADS=1 .venv/bin/python bench/project_structure_codes.py --bundle $SRC/outdoor --out $OUT/outdoor-codes \
  --fit-pairs data/benchmarks/synth-kitti/val data/benchmarks/synth-kitti-far/val --check-pairs data/benchmarks/synth-kitti/val
