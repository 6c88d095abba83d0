#!/usr/bin/env bash
# Train TransMVSNet on procedural scenes and compare it with the plane-sweep baseline on held-out scenes.
#
# Every step is a `geomvs` command; the run is deterministic (same seed, same machine, same loss curve).
# On the 2-core CPU of the README this takes about four and a half hours, most of it training.
#
#   bash experiments/synthetic_transmvsnet.sh [WORK_DIR]     (default: out/synthetic_transmvsnet)
#
# Stages (each skipped when its output exists, so an interrupted run can be started again; a larger
# STEPS=N or TUNE_STEPS=N continues that training exactly from its last checkpoint and predicts again):
#   1. data:     32 training scans (DTU training layout, 128x160) and 4 held-out scans 101-104 never seen in
#                training (DTU testing layout with ground-truth depth, point clouds and observation masks), rendered
#                twice: at 256x320, twice the training resolution (the official DTU testing, 1152x1600 after
#                training at 512x640, is 2.25 and 2.5 times), and at the training resolution 128x160; then 40 more training
#                scans 33-72 where half the surfaces are checkers (checker_share 0.5 instead of 0.1), many finer
#                than the 1/4-resolution first stage resolves
#   2. train:    3600 steps of batch 2 (7200 samples, two thirds of one epoch), 3 views, 128x160 crops,
#                Adam lr 5e-4 (the official 1e-3 is for 8 GPUs; lower for batch 2) without warm-up, halved
#                at steps 2800 and 3300 (the official epoch milestones lie beyond so short a run), the
#                official loss
#      tune:     1800 steps on the 40 checkered scans from those weights (--init: fresh Adam and schedule),
#                lr 2.5e-4 after a 100-step warm-up, halved at steps 1300 and 1600 (TUNE_STEPS=0: skip)
#   3. predict:  TransMVSNet with the official and with a wide depth search (the same weights, see wide_search)
#                and the plane sweep on the same held-out scans, views and pairs (5 views), at each resolution
#   4. fuse:     the same geometric fusion for both (confidence > 0.3, 5 of the 10 sources of the data
#                set's pair.txt agreeing: the official rule)
#   5. evaluate: depth (finest stage) and point cloud per scan -> {WORK_DIR}/comparison_2x.json (256x320) and
#                {WORK_DIR}/comparison.json (128x160)
set -euo pipefail
work=${1:-out/synthetic_transmvsnet}
steps=${STEPS:-3600}
tune_steps=${TUNE_STEPS:-1800}
mkdir -p "$work"

if [ ! -f "$work/train_data/lists/train.txt" ]; then
  geomvs synthetic --out "$work/train_data" --scans 1-32 --train-size 128 160 --num-points 200000 --seed 0
fi
if [ ! -f "$work/test_data_2x/lists/test.txt" ]; then
  geomvs synthetic --out "$work/test_data_2x" --scans 101-104 --train-size 128 160 --raw-size 256 320 --seed 0
fi
if [ ! -f "$work/test_data/lists/test.txt" ]; then
  geomvs synthetic --out "$work/test_data" --scans 101-104 --train-size 64 80 --raw-size 128 160 --seed 0
fi
if [ "$tune_steps" -gt 0 ] && [ ! -f "$work/tune_data/lists/train.txt" ]; then
  # Training never reads the clouds: few points keep this quick.
  geomvs synthetic --out "$work/tune_data" --scans 33-72 --train-size 128 160 --num-points 20000 --seed 0 \
    --checker-share 0.5
fi

if [ ! -f "$work/train/done-$steps" ]; then
  resume=()
  [ -f "$work/train/last.ckpt" ] && resume=(--resume)
  geomvs train --data "$work/train_data/dtu_training" --list "$work/train_data/lists/train.txt" \
    --out "$work/train" --nviews 3 --crop 128 160 --batch-size 2 --lr 5e-4 --max-steps "$steps" \
    --warmup-steps 0 --milestone-steps 2800 3300 --save-every-steps 100 --seed 1 --device cpu "${resume[@]}"
  touch "$work/train/done-$steps"
fi
weights="$work/train/last.ckpt"

tune="$work/tune-from-$steps"  # fine-tuning starts again when the first training ran longer
if [ "$tune_steps" -gt 0 ]; then
  if [ ! -f "$tune/done-$tune_steps" ]; then
    resume=()
    [ -f "$tune/last.ckpt" ] && resume=(--resume)
    geomvs train --data "$work/tune_data/dtu_training" --list "$work/tune_data/lists/train.txt" \
      --out "$tune" --init "$weights" --nviews 3 --crop 128 160 --batch-size 2 --lr 2.5e-4 \
      --max-steps "$tune_steps" --warmup-steps 100 --milestone-steps 1300 1600 --save-every-steps 100 --seed 2 \
      --device cpu "${resume[@]}"
    touch "$tune/done-$tune_steps"
  fi
  weights="$tune/last.ckpt"
fi

# TransMVSNet searches depth with the official DTU scripts' hypotheses (48, 32, 8) and spacings (4, 1, 0.5 base
# intervals), and, as transmvsnet-wide, with the paper's spacings 4, 2, 1 and 48, 48, 16 hypotheses: stages 2 and 3
# then search +-48 and +-8 base intervals around the previous depth instead of +-16 and +-2, the same weights.
# The wide search was chosen among 9 settings on scans that are not held out (4 new scans 73-76 and training scans
# 28 and 30, at 128x160).
wide_search=(--stage-depths 48 48 16 --interval-ratios 4 2 1)

# Predict, fuse and score every method on one held-out test set: compare TEST_DATA PREDICT_DIR JSON
compare() {
  local data=$1 predict=$2 json=$3
  for method in transmvsnet transmvsnet-wide plane-sweep; do
    local out="$predict/$method" options marker
    case $method in
      transmvsnet) options=(--estimator transmvsnet --checkpoint "$weights") ;;
      transmvsnet-wide) options=(--estimator transmvsnet --checkpoint "$weights" "${wide_search[@]}") ;;
      plane-sweep) options=(--estimator plane-sweep) ;;
    esac
    marker="$out/done"
    [ "$method" != plane-sweep ] && marker="$out/done-$steps-$tune_steps"  # new weights, new predictions
    if [ ! -f "$marker" ]; then
      rm -rf "$out"
      geomvs predict --layout dtu-test --data "$data/dtu_testing" --list "$data/lists/test.txt" \
        --out "$out" "${options[@]}" --nviews 5
      geomvs fuse --out "$out" --method geometric
      touch "$marker"
    fi
    for scan in $(cat "$data/lists/test.txt"); do
      local number=${scan#scan}
      # The testing cameras' depth line is 'min interval 192 max'; the loader widens the interval by 1.06.
      local interval
      interval=$(awk 'NR == 12 { print $2 * 1.06 }' "$data/dtu_testing/$scan/cams/00000000_cam.txt")
      geomvs evaluate --depth-est "$out/$scan/depth_est" --depth-gt "$data/dtu_training/Depths_raw/$scan" \
        --depth-gt-pattern 'depth_map_{view:04d}.pfm' --interval "$interval" \
        --pred "$out/$scan.ply" --gt "$data/Points/stl/stl$(printf %03d "$number")_total.ply" \
        --json "$out/$scan.scores.json"
    done
  done

  python - "$data" "$predict" "$json" <<'PY'
import json, statistics, sys
from pathlib import Path

data, predict, json_path = map(Path, sys.argv[1:])
scans = (data / "lists/test.txt").read_text().split()
table = {}
for method in ("transmvsnet", "transmvsnet-wide", "plane-sweep"):
    scores = [json.loads((predict / method / f"{scan}.scores.json").read_text()) for scan in scans]
    table[method] = {
        "mae_mm": statistics.mean(s["depth_maps"]["depth"]["mae"] for s in scores),
        "within_2_intervals_pct": statistics.mean(s["depth_maps"]["depth"]["within_interval"]["2.0"] for s in scores),
        "accuracy_mm": statistics.mean(s["point_cloud"]["dtu"]["accuracy"] for s in scores),
        "completeness_mm": statistics.mean(s["point_cloud"]["dtu"]["completeness"] for s in scores),
        "overall_mm": statistics.mean(s["point_cloud"]["dtu"]["overall"] for s in scores),
        "per_scan": dict(zip(scans, scores)),
    }
json_path.write_text(json.dumps(table, indent=2))
print(json_path)
print(f"{'method':<16} {'MAE mm':>8} {'<2 int %':>9} {'acc mm':>8} {'comp mm':>8} {'overall mm':>10}")
for method, row in table.items():
    print(f"{method:<16} {row['mae_mm']:8.2f} {row['within_2_intervals_pct']:9.1f} {row['accuracy_mm']:8.3f} "
          f"{row['completeness_mm']:8.3f} {row['overall_mm']:10.3f}")
PY
}

compare "$work/test_data_2x" "$work/predict_2x" "$work/comparison_2x.json"
compare "$work/test_data" "$work/predict" "$work/comparison.json"
