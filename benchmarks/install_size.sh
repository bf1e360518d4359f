#!/usr/bin/env bash
# The core install vs everything, each into a fresh venv from PyPI: distributions, wall time, size; then
# `lerobot-train --policy.type=gf_vla --help` in the core venv. Results: docs/results/install.md.
#   benchmarks/install_size.sh [python3.12] [workdir]
set -u
PY="${1:-python3.12}"
WORK="${2:-/tmp/install_size}"
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p "$WORK" && rm -rf "$WORK/src" && git clone -q "$REPO" "$WORK/src"
for kind in core full; do
  venv="$WORK/venv_$kind"; rm -rf "$venv"; "$PY" -m venv "$venv"; "$venv/bin/pip" install -q --upgrade pip >/dev/null
  spec="$WORK/src"; [ "$kind" = full ] && spec="$WORK/src[all,test]"
  start=$(date +%s); "$venv/bin/pip" install -q "$spec" >"$WORK/install_$kind.log" 2>&1; rc=$?; end=$(date +%s)
  echo "$kind rc=$rc seconds=$((end - start)) distributions=$("$venv/bin/pip" list --format=freeze | wc -l) size=$(du -sh "$venv" | cut -f1)"
done
(cd "$WORK" && HF_HUB_OFFLINE=1 "$WORK/venv_core/bin/lerobot-train" --policy.type=gf_vla --help >"$WORK/core_help.txt" 2>&1)
echo "core lerobot-train --policy.type=gf_vla --help: rc=$?"
