#!/usr/bin/env bash
# Idempotent set-up on a fresh Debian machine: system packages, a virtual environment,
# the CPU torch wheel, and the project in editable mode. Safe to run again: each step
# checks before it acts.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}

# --- system packages (Open3D's wheel links libGL/libEGL/libusb/libudev/libX11; tests drive chromium)
need=()
for pkg in libgl1 libegl1 libusb-1.0-0 libudev1 libx11-6 libgomp1 chromium; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "[setup] installing system packages: ${need[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
fi

# --- virtual environment
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PY" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
# --- CPU torch first, pinned: any other torch request would pull a multi-GB CUDA build.
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null; then
  echo "[setup] installing torch==2.13.0 (CPU wheel)"
  $PIP install -q "torch==2.13.0"
fi
# --- the project, editable, with test extras (re-run only when pyproject changes)
stamp="$VENV/.fm-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "[setup] installing fusionmapping-studio (editable) and its dependencies"
  $PIP install -q -e ".[dev]" "torch==2.13.0"
  touch "$stamp"
fi
# Rerun: no usage analytics from here (no network anyway).
"$VENV/bin/python" -m rerun analytics disable >/dev/null 2>&1 || true
echo "[setup] ready: $VENV"
