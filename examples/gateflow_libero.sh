#!/usr/bin/env bash
# GateFlow's Tables 2-3 at small scale on LIBERO-Object (issue 20): the five arms of examples/gateflow_metaworld.sh
# (PI05, GF-VLA with H entering the last VLM layer and at layer 0, the fixed-0.5 and random gates) on one task's
# scripted demonstrations, the same data, steps and seeds across arms, evaluated on LIBERO's fixed initial states
# 0-29 (all held out: the data comes from scenes drawn by LIBERO's placement sampler).
#   examples/gateflow_libero.sh [task_id] [train_seeds] [output_dir] [lerobot-vla-main flags...]
# NOT RUN on the 2-core CPU: at 64 px the PI05 base reaches 0-10 % on held-out scenes under every recipe tried
# there (docs/results/base_checks.md), so the table could not rank the gates. Run it where 128 px is affordable:
#   IMAGE_SIZE=128 examples/gateflow_libero.sh 0 0,1
# IMAGE_SIZE sets the cameras and the pi presets' policy.image_resolution together (64 by default).
# ACTION_NOISE: noise injection on the expert's executed moves (lerobot-vla-data libero --action-noise; 0 by default).
# CONDITIONS defaults to clean and cosine_sine (CONDITIONS=clean,cosine,sine,cosine_sine for Table 3's three); on
# LeRobot 0.7 a perturbed LIBERO env takes one task per lerobot-eval (docs/libero.md), as this script runs.
# RUNS and CONDITIONS (comma lists of lerobot-vla-main --runs / --conditions) choose a part of the table, e.g.
#   RUNS=libero_pi05 CONDITIONS=clean examples/gateflow_libero.sh 0 0      # the base check alone
# Every finished training and evaluation is reused, and an interrupted run continues where it stopped
# (docs/main_job.md). IMPORT_SUMMARY: a finished summary.json whose trials are taken instead of run again.
# Cost at 64 px on a 2-core CPU, the job's estimate (with clean and cosine_sine): about 3 h per training seed
# (about 50 min per training on one thread, two at a time, and about a minute per evaluation episode).
set -euo pipefail
TASK=${1:-0}
SEEDS=${2:-0}
OUT=${3:-outputs/gateflow_libero_task${TASK}}
SIZE=${IMAGE_SIZE:-64}
exec env OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 "$(dirname "$0")/../scripts/main.sh" \
    --runs="${RUNS:-libero_pi05,libero_gf_vla,libero_gf_vla_layer0,libero_gf_vla_fixed,libero_gf_vla_random}" \
    --conditions="${CONDITIONS:-clean,cosine_sine}" --libero-tasks="$TASK" --libero-episodes-per-task=40 \
    --libero-init-states=sampled --libero-action-noise="${ACTION_NOISE:-0}" --libero-steps=3000 \
    --libero-eval-episodes=30 --image-size="$SIZE" --train-flags="--policy.image_resolution=[$SIZE,$SIZE]" \
    --train-seeds="$SEEDS" --train-jobs=2 --eval-jobs=2 --output-dir="$OUT" \
    ${IMPORT_SUMMARY:+--import-summary="$IMPORT_SUMMARY"} "${@:4}"
