#!/bin/sh
# Session 17: the four bundles of session 16 with KPConv's influences as one product a stage
# (bench/gram_kpconv_distances.py). $1: session 16's models folder (git archive 0074055 models |
# tar -x -C /tmp/s16all: /tmp/s16all/models); $2: where the new bundles go (default runs/s17).
# Indoor bundles are checked on synth-match test clouds, the outdoor one on synth-kitti val clouds.
set -e
SRC=${1:?session 16 models folder}; OUT=${2:-runs/s17}
for b in indoor indoor-amr indoor-peal; do
  OMP_NUM_THREADS=1 .venv/bin/python bench/gram_kpconv_distances.py --bundle $SRC/$b --out $OUT/$b-gram
done
OMP_NUM_THREADS=1 .venv/bin/python bench/gram_kpconv_distances.py --bundle $SRC/outdoor --out $OUT/outdoor-gram \
  --check-pairs data/benchmarks/synth-kitti/val
