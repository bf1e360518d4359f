#!/usr/bin/env bash
# Set up what is missing, then run the main job (see README): make the data, train, evaluate, report.
# Arguments go to `lerobot-vla-main` (`scripts/main.sh --help` lists them).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
for arg in "$@"; do  # --help needs no set-up: answer at once when the environment is already there
  if [[ "$arg" == "-h" || "$arg" == "--help" ]] && [[ -x "$here/../.venv/bin/lerobot-vla-main" ]]; then
    exec "$here/../.venv/bin/lerobot-vla-main" --help
  fi
done
source "$here/setup.sh"
cd "$REPO_ROOT"
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TRANSFORMERS_OFFLINE=1 WANDB_MODE="${WANDB_MODE:-disabled}"
exec lerobot-vla-main "$@"
