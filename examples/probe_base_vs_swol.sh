#!/usr/bin/env bash
# Probe curves of a tiny pi0 and its SWOL version trained on the same made MetaWorld data (issue 8's demo).
#   examples/probe_base_vs_swol.sh [output_dir] [steps]
# Makes 4 tasks x 8 expert episodes at 32x32 with 4 paraphrased instructions per task, trains vla_ext_pi0 and
# swol_pi0 (tiny sizes, same seed and steps), then runs lerobot-vla-probe on both checkpoints with the frames of
# the same dataset: the semantic probe is tested on the held-out paraphrase of each task (the paper's protocol).
set -euo pipefail
OUT=${1:-outputs/probe_demo}
STEPS=${2:-2000}
source "$(dirname "$0")/../scripts/setup.sh"
TINY=(--policy.paligemma_size=gemma_tiny --policy.action_expert_size=gemma_tiny_expert
      --policy.vision_variant=siglip_tiny --policy.text_tokenizer_name=lerobot_vla_ext/byte-tokenizer
      --policy.image_resolution=[32,32] --policy.dtype=float32 --policy.tokenizer_max_length=48
      --policy.chunk_size=10 --policy.n_action_steps=10 --policy.device=cpu --policy.push_to_hub=false
      --policy.optimizer_lr=3e-4 --policy.scheduler_warmup_steps=100 --policy.scheduler_decay_steps="$STEPS")
[ -d "$OUT/data" ] || lerobot-vla-data metaworld --root "$OUT/data" --tasks reach-v3,push-v3,button-press-v3,drawer-open-v3 \
    --episodes-per-task 8 --image-height 32 --image-width 32 --instructions-per-task 4
# A finished run is reused only when it reached this STEPS; a run of another length is an error, not a reuse.
trained_steps() {  # the step of a run's last checkpoint, 0 when it has none
  local state="$1/checkpoints/last/training_state/training_step.json"
  [ -f "$state" ] && python -c 'import json, sys; print(json.load(open(sys.argv[1]))["step"])' "$state" || echo 0
}
for TYPE in vla_ext_pi0 swol_pi0; do
  EXTRA=()
  [ "$TYPE" = swol_pi0 ] && EXTRA=(--policy.swol_target_layer=1)
  DONE=$(trained_steps "$OUT/$TYPE")
  if [ "$DONE" != 0 ] && [ "$DONE" != "$STEPS" ]; then
    echo "$OUT/$TYPE was trained for $DONE steps, not $STEPS: use another output dir or delete it." >&2
    exit 2
  fi
  [ "$DONE" = "$STEPS" ] || lerobot-train --policy.type=$TYPE "${TINY[@]}" "${EXTRA[@]}" \
      --dataset.repo_id=local/probe_demo --dataset.root="$OUT/data" --steps="$STEPS" --batch_size=16 \
      --num_workers=1 --seed=1000 --log_freq=200 --save_freq="$STEPS" --trackio.enable=false --output_dir="$OUT/$TYPE"
done
lerobot-vla-probe --policy.path="$OUT/vla_ext_pi0/checkpoints/last/pretrained_model" \
    --compare.path="$OUT/swol_pi0/checkpoints/last/pretrained_model" \
    --dataset.root="$OUT/data" --layers=all --output-dir="$OUT/probes" \
    --semantic-epochs=${EPOCHS:-15} --dynamics-epochs=${EPOCHS:-15}
