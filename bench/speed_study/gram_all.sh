#!/bin/sh
# Session 17: the four shipped bundles with KPConv's influences as one product a stage
# (bench/gram_kpconv_distances.py). $1: where the new bundles go (default runs/s17). Indoor bundles
# are checked on synth-match test clouds, the outdoor one on synth-kitti val clouds.
set -e
OUT=${1:-runs/s17}
for b in indoor indoor-amr indoor-peal; do
  OMP_NUM_THREADS=1 .venv/bin/python bench/gram_kpconv_distances.py --bundle models/$b --out $OUT/$b-gram
done
OMP_NUM_THREADS=1 .venv/bin/python bench/gram_kpconv_distances.py --bundle models/outdoor --out $OUT/outdoor-gram \
  --check-pairs data/benchmarks/synth-kitti/val
