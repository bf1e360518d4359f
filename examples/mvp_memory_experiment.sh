#!/usr/bin/env bash
# MVP on the cue-memory task (issue 6's experiments), on a CPU:
#   1. memory: K = 8 vs K = 0 (Markovian), both with SO(3) feedback learning (z, +-45 deg), clean evaluation;
#      and the same pair without SO(3);
#   2. feedback learning: K = 8 with vs without SO(3) augmentation, evaluated under the action-frame rotation
#      perturbation (the env executes R^T a, R about z within +-45 deg per episode) and clean.
#   examples/mvp_memory_experiment.sh [output_dir] [steps] [eval_episodes]
set -euo pipefail
OUT=${1:-outputs/mvp_memory}
STEPS=${2:-1500}
EPISODES=${3:-50}
source "$(dirname "$0")/../scripts/setup.sh"
[ -d "$OUT/data" ] || lerobot-vla-data memory_cue --root "$OUT/data" --episodes 200 --image-size 32
train() {  # name, extra flags...
  local name=$1; shift
  [ -d "$OUT/$name/checkpoints/last" ] || lerobot-train --config_path=configs/mvp_memory_cue_cpu.json \
      --dataset.repo_id=local/memory_cue --dataset.root="$OUT/data" --steps="$STEPS" --seed=1000 \
      --save_freq="$STEPS" --output_dir="$OUT/$name" "$@"
}
evaluate() {  # name, tag, extra flags...
  local name=$1 tag=$2; shift 2
  [ -f "$OUT/eval/$name-$tag/eval_info.json" ] || lerobot-eval \
      --policy.path="$OUT/$name/checkpoints/last/pretrained_model" --env.type=vla_ext_memory_cue \
      --eval.n_episodes="$EPISODES" --eval.batch_size=10 --seed=2000 --output_dir="$OUT/eval/$name-$tag" "$@"
}
train k8_so3 --policy.history_length=8
train k0_so3 --policy.history_length=0
train k8_noso3 --policy.history_length=8 --policy.so3_mode=off
train k0_noso3 --policy.history_length=0 --policy.so3_mode=off
for name in k8_so3 k0_so3 k8_noso3 k0_noso3; do
  evaluate "$name" clean
  evaluate "$name" rotated --env.action_rotation.mode=z --env.action_rotation.max_angle_deg=45
done
python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = ["| checkpoint | evaluation | success | episodes |", "|---|---|---:|---:|"]
for path in sorted((out / "eval").glob("*/eval_info.json")):
    overall = json.loads(path.read_text())["overall"]
    name, tag = path.parent.name.split("-")
    rows.append(f"| {name} | {tag} | {overall['pc_success']:.1f} % | {overall['n_episodes']} |")
(out / "results.md").write_text("\n".join(rows) + "\n")
print("\n".join(rows))
PY
