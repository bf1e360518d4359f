#!/usr/bin/env bash
# Idempotent set-up shared by scripts/main.sh and scripts/test.sh (sourced, not run):
#   1. Debian packages the simulator and video decoding need (libosmesa6, ffmpeg), installed when root;
#   2. a Python >= 3.12 (python3.12/python3.13/python3 on PATH, else pyenv), found without hard-coding;
#   3. the virtual environment .venv in the repository with the project installed (editable, with tests).
# Re-running costs a few seconds: the install step is skipped while pyproject.toml is unchanged.
set -euo pipefail

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$REPO_ROOT/.venv"
APT_PACKAGES=(libosmesa6 ffmpeg)

log() { printf '[setup] %s\n' "$*" >&2; }

install_apt_packages() {
  local missing=()
  for pkg in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
  [ ${#missing[@]} -eq 0 ] && return 0
  if [ "$(id -u)" -ne 0 ]; then
    log "missing Debian packages: ${missing[*]}; not root, so install them yourself:"
    log "  sudo apt-get install -y ${missing[*]}"
    return 0
  fi
  log "installing Debian packages: ${missing[*]}"
  DEBIAN_FRONTEND=noninteractive apt-get update -q >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null
}

python_is_312_or_newer() {
  "$@" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1
}

find_python() {
  local candidate
  for candidate in python3.12 python3.13 python3.14 python3; do
    if command -v "$candidate" >/dev/null 2>&1 && python_is_312_or_newer "$candidate"; then
      command -v "$candidate"
      return 0
    fi
  done
  # pyenv shims answer `command -v` but fail unless the version is selected: ask pyenv directly.
  if command -v pyenv >/dev/null 2>&1; then
    local version
    for version in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])(\.[0-9]+)?$' | sort -V); do
      candidate="$(pyenv root)/versions/$version/bin/python3"
      if [ -x "$candidate" ] && python_is_312_or_newer "$candidate"; then
        echo "$candidate"
        return 0
      fi
    done
  fi
  return 1
}

ensure_venv() {
  if [ ! -x "$VENV/bin/python" ] || ! python_is_312_or_newer "$VENV/bin/python"; then
    local python
    if ! python="$(find_python)"; then
      log "no Python >= 3.12 found (looked for python3.12, python3.13, python3.14, python3 on PATH and in pyenv)."
      log "Install one (e.g. 'pyenv install 3.12' or Debian's python3.12) and run this command again."
      exit 1
    fi
    log "creating $VENV with $python ($("$python" --version 2>&1))"
    rm -rf "$VENV"
    "$python" -m venv "$VENV"
  fi
  local stamp="$VENV/.lerobot_vla_ext-installed"
  local want
  want="$(sha256sum "$REPO_ROOT/pyproject.toml" | cut -d' ' -f1)"
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    log "installing the project and its dependencies into $VENV (first time: several minutes)"
    local pip_log="$VENV/pip-install.log"
    if ! { "$VENV/bin/python" -m pip install --upgrade pip && "$VENV/bin/python" -m pip install -e "$REPO_ROOT[all,test]"; } \
        >"$pip_log" 2>&1; then
      tail -n 40 "$pip_log" >&2
      log "pip install failed; the full log is $pip_log"
      exit 1
    fi
    echo "$want" >"$stamp.tmp" && mv "$stamp.tmp" "$stamp"
  fi
}

install_apt_packages
ensure_venv
export PATH="$VENV/bin:$PATH"
# LIBERO offline: assets linked where hf-libero looks, its config written (no prompt); idempotent. The config
# is this environment's own (LIBERO's default, ~/.libero, is shared by every checkout of the user).
export LIBERO_CONFIG_PATH="${LIBERO_CONFIG_PATH:-$VENV/libero}"
lerobot-vla-libero check >/dev/null || lerobot-vla-libero setup >&2
# Off-screen MuJoCo rendering on CPU.
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-osmesa}"
