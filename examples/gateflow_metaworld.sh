#!/usr/bin/env bash
# GateFlow's Tables 2-3 at small scale on MetaWorld (issue 20): PI05 vs GF-VLA (transport gate with H taken
# entering the last VLM layer, and at layer 0) vs the fixed-0.5 and random gates, on the same 20 scripted
# episodes per task, 2,000 steps, evaluated clean, under the cosine, sine and cosine+sine observation signals
# and under the action-frame rotation, 30 episodes per training seed and condition.
#   examples/gateflow_metaworld.sh [task] [train_seeds] [output_dir]
# One training seed takes about 2 h on a 2-core CPU (118 and 122 min measured on button-press, 99 and about 118 on drawer-open, the latter with six conditions:
# 5 trainings and 750 evaluation episodes, two processes at a time); run it again with more seeds (e.g. 0,1) to add them: finished trainings
# and evaluations are reused, and an interrupted run continues where it stopped (docs/main_job.md). In a fresh checkout (no outputs/), the
# committed table's seeds are taken from its summary.json instead of being run again:
#   IMPORT_SUMMARY=docs/results/gateflow_metaworld/summary.json examples/gateflow_metaworld.sh button-press-v3 0,1
# CONDITIONS (a comma list of lerobot-vla-main --conditions) replaces the five default conditions, e.g. adding
# cosine_sine_half (the signal at half spread; not the paper's):
#   CONDITIONS=clean,cosine,sine,cosine_sine,rotation,cosine_sine_half examples/gateflow_metaworld.sh drawer-open-v3 0
# RUNS (a comma list of lerobot-vla-main --runs) replaces the five arms, e.g. the literal Algorithm 1 and the
# authors' reading added to the committed table (its five arms imported, only the two new ones run):
#   RUNS=pi05,gf_vla,gf_vla_layer0,gf_vla_fixed,gf_vla_random,gf_vla_raw,gf_vla_authors \
#   IMPORT_SUMMARY=docs/results/gateflow_metaworld/summary.json examples/gateflow_metaworld.sh button-press-v3 0
set -euo pipefail
TASK=${1:-button-press-v3}
SEEDS=${2:-0}
OUT=${3:-outputs/gateflow_mw_${TASK}}
exec "$(dirname "$0")/../scripts/main.sh" --runs="${RUNS:-pi05,gf_vla,gf_vla_layer0,gf_vla_fixed,gf_vla_random}" \
    --tasks="$TASK" --episodes-per-task=20 --steps=2000 --train-seeds="$SEEDS" --eval-episodes=30 \
    --eval-episode-length=150 --train-jobs=2 --eval-jobs=2 --output-dir="$OUT" \
    ${CONDITIONS:+--conditions="$CONDITIONS"} ${IMPORT_SUMMARY:+--import-summary="$IMPORT_SUMMARY"}
