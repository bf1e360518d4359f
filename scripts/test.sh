#!/usr/bin/env bash
# Set up what is missing, then run the whole test suite on CPU, offline. Extra arguments go to pytest
# (e.g. `scripts/test.sh -m "not slow"` for the fast inner loop).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$REPO_ROOT"
# Tests must never reach the Hugging Face hub: an accidental access fails loudly.
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TRANSFORMERS_OFFLINE=1 WANDB_MODE=disabled
# setup.sh installed the `libero` extra and ran `lerobot-vla-libero setup`: LIBERO tests must run, not skip.
export VLA_EXT_REQUIRE_LIBERO=1
# Two workers, each running whole test files (module fixtures are built once), each computing on one thread (the
# CLIs they start too), so that two at a time use a 2-core machine without oversubscribing it.
# VLA_EXT_TEST_WORKERS=0 runs in one process with the default threads; a later -n in the arguments wins.
WORKERS="${VLA_EXT_TEST_WORKERS:-2}"
if [ "$WORKERS" != 0 ]; then
  export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
fi
exec python -m pytest -n "$WORKERS" --dist loadfile "$@"
