#!/usr/bin/env bash
# SWOL's low-data claim at small scale (issue 20): SWOL on pi0 and on pi0.5 against their bases, trained on
# EPISODES expert episodes per task of button-press-v3 and reach-v3 (4 paraphrased instructions per task, so
# the probes can hold instructions out), 2,000 steps, evaluated clean and under the cosine+sine signal, 30
# episodes per task, training seed and condition; then lerobot-vla-probe (held-out-instruction split) of each
# base against its SWOL model, per training seed.
#   examples/swol_low_data.sh [episodes_per_task] [train_seeds] [output_dir]
# One data size and one seed take about 1.5-2 h on a 2-core CPU for the main-job part (4 trainings, 480
# evaluation episodes: 113 min at 5 episodes, 112 min at 20); the 2 probe runs add about 10 min at 5 episodes
# per task. The probe's cost grows with the frames (at every frame of 20 episodes, one layer of one model took
# 9.6 min on a busy machine, and a pair probes 5 layers of 2 models), so the probes take every PROBE_STRIDE-th
# frame of each episode (default EPISODES / 5: 1 at 5 episodes, 4 at 20), the same number of probe samples at
# every data size. Run it again with more seeds (e.g. 0,1) to add them:
# finished stages are reused. In a fresh checkout, continue a committed table with its summary (the trials in it
# are not trained again):
#   IMPORT_SUMMARY=docs/results/swol_low_data_5ep/summary.json examples/swol_low_data.sh 5 0,1
# An imported trial has no checkpoint here, so its probes are skipped (they are in its committed folder).
# The probes train EPOCHS epochs (default 15; the paper's 500 / 200 take hours per checkpoint on this CPU).
set -euo pipefail
EPISODES=${1:-5}
SEEDS=${2:-0}
OUT=${3:-outputs/swol_low_data_${EPISODES}ep}
PROBE_STRIDE=${PROBE_STRIDE:-$(( EPISODES >= 5 ? EPISODES / 5 : 1 ))}
HERE="$(cd "$(dirname "$0")" && pwd)"
"$HERE/../scripts/main.sh" --runs=pi0,swol_pi0,pi05,swol_pi05 --tasks=button-press-v3,reach-v3 \
    --episodes-per-task="$EPISODES" --instructions-per-task=4 --steps=2000 --train-seeds="$SEEDS" \
    --conditions=clean,cosine_sine --eval-episodes=30 --eval-episode-length=150 --train-jobs=2 --eval-jobs=2 \
    --output-dir="$OUT" ${IMPORT_SUMMARY:+--import-summary="$IMPORT_SUMMARY"}
source "$HERE/../scripts/setup.sh"
checkpoint() { echo "$OUT/train/$1/output/checkpoints/last/pretrained_model"; }
for seed in ${SEEDS//,/ }; do
  suffix=$([ "$seed" = 0 ] && echo "" || echo "-seed$seed")
  for base in pi0 pi05; do
    probes="$OUT/probes/${base}${suffix}"
    if [ ! -d "$(checkpoint "$base$suffix")" ] || [ ! -d "$(checkpoint "swol_$base$suffix")" ]; then
      echo "probes of $base$suffix skipped: its checkpoints are not in $OUT (an imported trial)"; continue
    fi
    [ -f "$probes/probes.csv" ] || lerobot-vla-probe --policy.path="$(checkpoint "$base$suffix")" \
        --compare.path="$(checkpoint "swol_$base$suffix")" --dataset.root="$OUT/datasets/metaworld" \
        --split=instruction --layers=all --semantic-epochs="${EPOCHS:-15}" --dynamics-epochs="${EPOCHS:-15}" \
        --frame-stride="$PROBE_STRIDE" --output_dir="$probes"
  done
done
