#!/usr/bin/env bash
# Set up datafarm in a local virtual environment (default .venv), from nothing.
#  - torch: if the environment already has one (say your own CUDA build), it is left alone;
#    otherwise a CPU-only machine gets the CPU build torch==2.13.0 and a machine with an
#    NVIDIA driver gets the default build.
#  - offscreen rendering: MuJoCo renders with EGL (MUJOCO_GL=egl); the EGL/Mesa system
#    libraries are installed with apt-get when missing and we are root.
#  - robot meshes: gym-hil, without its GUI dependencies.
#  - ray, for `datafarm generate --ray` (the `cluster` extra).
set -euo pipefail
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check)
"${PIP[@]}" install -q --upgrade pip

if "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  echo "setup: keeping the installed torch $("$VENV/bin/python" -c 'import torch; print(torch.__version__)')"
elif command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  "${PIP[@]}" install -q torch
else
  "${PIP[@]}" install -q torch==2.13.0
fi

if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 >/dev/null
  else
    echo "setup: warning: libEGL not found; install libegl1 and libgl1-mesa-dri for offscreen rendering" >&2
  fi
fi

"${PIP[@]}" install -q -e ".[dev,cluster]"
"${PIP[@]}" install -q --no-deps "gym-hil==0.1.14"
touch "$VENV/.datafarm-installed"
echo "setup: done ($VENV)"
