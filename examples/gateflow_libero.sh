#!/usr/bin/env bash
# GateFlow's Tables 2-3 at small scale on LIBERO-Object (issue 20): the five arms of examples/gateflow_metaworld.sh
# (PI05, GF-VLA with H entering the last VLM layer and at layer 0, the fixed-0.5 and random gates) on one task's
# scripted demonstrations, the same data, steps and seeds across arms, evaluated on LIBERO's fixed initial states
# 0, 1, ... (held out: the data comes from sampled scenes).
#   examples/gateflow_libero.sh [task_id] [train_seeds] [output_dir]
# Recipe (docs/results/base_checks.md): 40 demonstrations from sampled scenes with noise injection (std 0.3 on the
# executed translation, the expert's action recorded), 3,000 steps, 64 px.
# Cost on a 2-core CPU: about 50 min per training on one thread (two at a time) and about a minute per evaluation
# episode, so one training seed with clean and cosine+sine at 30 episodes is about 4.5 h. Split it across
# sessions: every finished training and evaluation is reused, and an interrupted run continues where it stopped
# (docs/main_job.md). RUNS and CONDITIONS (comma lists of lerobot-vla-main --runs / --conditions) choose a part:
#   RUNS=libero_pi05,libero_gf_vla CONDITIONS=clean examples/gateflow_libero.sh 0 0
# IMPORT_SUMMARY: a committed summary.json whose trials are taken instead of run again (fresh checkout).
set -euo pipefail
TASK=${1:-0}
SEEDS=${2:-0}
OUT=${3:-outputs/gateflow_libero_task${TASK}}
exec env OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 "$(dirname "$0")/../scripts/main.sh" \
    --runs="${RUNS:-libero_pi05,libero_gf_vla,libero_gf_vla_layer0,libero_gf_vla_fixed,libero_gf_vla_random}" \
    --conditions="${CONDITIONS:-clean,cosine_sine}" --libero-tasks="$TASK" --libero-episodes-per-task=40 \
    --libero-init-states=sampled --libero-action-noise=0.3 --libero-steps=3000 --libero-eval-episodes=30 \
    --train-seeds="$SEEDS" --train-jobs=2 --eval-jobs=2 --output-dir="$OUT" \
    ${IMPORT_SUMMARY:+--import-summary="$IMPORT_SUMMARY"}
