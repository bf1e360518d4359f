#!/usr/bin/env bash
# MVP's attention analysis (appendix A.4) on evaluation inputs: K = 8 with and without SO(3) feedback learning,
# trained as examples/mvp_memory_experiment.sh trains them, analysed on 20 frames of held-out episodes (a
# memory-cue dataset made with another seed), never augmented (lerobot-vla-attention switches SO(3) off).
#   examples/mvp_attention.sh [output_dir] [steps]
set -euo pipefail
OUT=${1:-outputs/mvp_attention}
STEPS=${2:-1200}
source "$(dirname "$0")/../scripts/setup.sh"
[ -d "$OUT/data" ] || lerobot-vla-data memory_cue --root "$OUT/data" --episodes 200 --image-size 32
[ -d "$OUT/heldout" ] || lerobot-vla-data memory_cue --root "$OUT/heldout" --episodes 20 --image-size 32 --seed 1
for name in k8_so3 k8_noso3; do
  EXTRA=(--policy.history_length=8)
  [ "$name" = k8_noso3 ] && EXTRA+=(--policy.so3_mode=off)
  [ -f "$OUT/$name/checkpoints/last/pretrained_model/model.safetensors" ] || lerobot-train \
      --config_path=configs/mvp_memory_cue_cpu.json --dataset.repo_id=local/memory_cue --dataset.root="$OUT/data" \
      --steps="$STEPS" --seed=1000 --save_freq="$STEPS" --output_dir="$OUT/$name" "${EXTRA[@]}"
done
lerobot-vla-attention --policy.path="$OUT/k8_so3/checkpoints/last/pretrained_model" \
    --compare.path="$OUT/k8_noso3/checkpoints/last/pretrained_model" --dataset.root="$OUT/heldout" \
    --dataset.repo_id=local/memory_cue --num-samples 20 --output "$OUT/attention.json"
