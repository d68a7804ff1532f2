#!/usr/bin/env bash
# Installs blendbench and everything it needs (system packages via apt, Python via pip).
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    export DEBIAN_FRONTEND=noninteractive
    pkgs="pocl-opencl-icd ocl-icd-libopencl1 clinfo chromium libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libgl-dev libegl-dev postgresql"
    missing=$(for p in $pkgs; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
    if [ -n "$missing" ]; then
        apt-get update -qq && apt-get install -y -qq --no-install-recommends $missing
    fi
fi
# torch first, pinned: the CPU build on disk (a bare `torch` would pull a CUDA build).
python -m pip install -q torch==2.13.0
python -m pip install -q -e '.[dev]'
if [ "${CI:-}" = "true" ]; then
    # CI: a backend the README promises (tflite-runtime's venv, PoCL) that cannot be set up fails the run here
    blendbench setup-runtimes
    clinfo -l 2>/dev/null | grep -q "Platform" || { echo "error: no OpenCL platform after installing PoCL" >&2; exit 1; }
else
    blendbench setup-runtimes || echo "warning: side runtimes not set up; their backends will be skipped"
fi
