#!/usr/bin/env bash
# Runs the classical baselines on the real pairs of ../shared/data and writes
# the tables to runs/real/ (text) and JSON rows beside them. Used for docs/RESULTS.md.
#   bash bench/eval_real.sh [method ...]
# AUTO_SCALE=1 leaves out --voxel-size, so amr-onnx methods choose the scale themselves (the
# success thresholds keep their --threshold-scale: that is the criterion, not an option).
# KINECT_LO=DIR also runs the cropped low-overlap Kinect pairs of bench/make_kinect_lowoverlap.py,
# randomly rotated.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data/real}
OUT=${OUT:-runs/real}
AMR=${AMR:-.venv/bin/amr}
# OPTIONS="--option bundle=DIR": passed to every eval (the method's options)
OPTIONS=${OPTIONS:-}
mkdir -p "$OUT"
methods=("$@")
voxel() { [ -n "${AUTO_SCALE:-}" ] || echo "--voxel-size $1"; }
[ ${#methods[@]} -eq 0 ] && methods=(fpfh-ransac-icp fpfh-ransac fgr-icp fpfh-ransac-gicp)
export OMP_NUM_THREADS=1
for m in "${methods[@]}"; do
    $AMR eval --quiet --method "$m" $OPTIONS --pairs "$DATA/stanford_bunny_scans" $(voxel 0.002) \
        --threshold-scale 0.08 --out "$OUT/bunny_$m.json" > "$OUT/bunny_$m.txt"
    $AMR eval --quiet --method "$m" $OPTIONS --pairs "$DATA/7scenes_redkitchen_kinect_frames" $(voxel 0.025) \
        --out "$OUT/kinect_$m.json" > "$OUT/kinect_$m.txt"
    $AMR eval --quiet --method "$m" $OPTIONS --pairs "$DATA/7scenes_redkitchen_kinect_frames" $(voxel 0.025) \
        --random-rotation 180 --out "$OUT/kinect_rot_$m.json" > "$OUT/kinect_rot_$m.txt"
    $AMR eval --quiet --method "$m" $OPTIONS --pairs "$DATA/lidar_pair_small_gicp" $(voxel 0.25) \
        --primary kitti_rre5_rte2 --out "$OUT/lidar_$m.json" > "$OUT/lidar_$m.txt"
    sets=(bunny kinect kinect_rot lidar)
    if [ -n "${KINECT_LO:-}" ]; then
        $AMR eval --quiet --method "$m" $OPTIONS --pairs "$KINECT_LO" $(voxel 0.025) --random-rotation 180 \
            --out "$OUT/kinect_lo_rot_$m.json" > "$OUT/kinect_lo_rot_$m.txt"
        sets+=(kinect_lo_rot)
    fi
    for f in "${sets[@]}"; do echo "$m $f: $(tail -1 "$OUT/${f}_$m.txt")"; done
done
