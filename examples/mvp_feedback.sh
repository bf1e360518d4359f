#!/usr/bin/env bash
# MVP's feedback learning re-tested (issue 20) on the cue-memory task, with what the first attempt suggested
# (docs/results/mvp_memory.md): 3,000 steps instead of 1,200, past frames pooled to 4 x 4 instead of 2 x 2 (16
# tokens per frame, the paper's pretraining setting, so the agent's displacement after each action is visible
# in the history), K = 8 with vs without SO(3) augmentation, evaluated clean and under the rotated controller
# (the env executes R^T a, R about z within +-45 deg per episode), 50 episodes per training seed and condition;
# then the attention shares of the cognition token on 20 frames of held-out episodes, per seed.
#   examples/mvp_feedback.sh [train_seeds] [output_dir]
# Two seeds take about 1.5 h on a 2-core CPU: about 0.7 s per step with two trainings at once, since the 4 x 4
# pooled history is 4 times longer than the preset's (the job's printed estimate assumes the 2 x 2 preset and is
# too low). Finished stages are reused when it is run again.
# RUNS (a comma list of lerobot-vla-main --runs) replaces the two arms; with IMPORT_SUMMARY the committed table's
# trials are taken from its summary.json and only the new arms run, e.g. memory's effect with and without SO(3)
# (K = 0 arms on the same episodes; ATTENTION=0 skips the attention step, whose checkpoints are not retrained):
#   RUNS=cue_mvp_k8,cue_mvp_k8_noso3,cue_mvp_k0,cue_mvp_k0_noso3 ATTENTION=0 \
#   IMPORT_SUMMARY=docs/results/mvp_feedback/summary.json examples/mvp_feedback.sh 0,1 outputs/mvp_memory_arms
set -euo pipefail
SEEDS=${1:-0,1}
OUT=${2:-outputs/mvp_feedback}
HERE="$(cd "$(dirname "$0")" && pwd)"
"$HERE/../scripts/main.sh" --runs="${RUNS:-cue_mvp_k8,cue_mvp_k8_noso3}" --conditions=clean,rotation --cue-steps=3000 \
    --train-flags="--policy.pool_size=[4,4]" --train-seeds="$SEEDS" --eval-episodes=50 --train-jobs=2 \
    --eval-jobs=2 --output-dir="$OUT" ${IMPORT_SUMMARY:+--import-summary="$IMPORT_SUMMARY"}
[ "${ATTENTION:-1}" = 0 ] && exit 0
source "$HERE/../scripts/setup.sh"
[ -d "$OUT/heldout" ] || lerobot-vla-data memory_cue --root "$OUT/heldout" --episodes 20 --image_size 32 --seed 1
checkpoint() { echo "$OUT/train/$1/output/checkpoints/last/pretrained_model"; }
for seed in ${SEEDS//,/ }; do
  suffix=$([ "$seed" = 0 ] && echo "" || echo "-seed$seed")
  [ -f "$OUT/attention$suffix.json" ] || lerobot-vla-attention --policy.path="$(checkpoint "cue_mvp_k8$suffix")" \
      --compare.path="$(checkpoint "cue_mvp_k8_noso3$suffix")" --dataset.root="$OUT/heldout" \
      --dataset.repo_id=local/memory_cue --num_samples=20 --output="$OUT/attention$suffix.json"
done
