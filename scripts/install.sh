#!/usr/bin/env bash
# Installs blendbench and everything it needs (system packages via apt, Python via pip).
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    export DEBIAN_FRONTEND=noninteractive
    pkgs="pocl-opencl-icd ocl-icd-libopencl1 clinfo chromium libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libgl-dev libegl-dev postgresql valgrind"
    # the litert-arm64 backend (LiteRT's aarch64 kernels under qemu-user): qemu runs the arm64 root that
    # `blendbench setup-runtimes` unpacks with debootstrap --foreign (no binfmt_misc, no chroot needed)
    pkgs="$pkgs qemu-user-static debootstrap"
    missing=$(for p in $pkgs; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
    if [ -n "$missing" ]; then
        apt-get update -qq && apt-get install -y -qq --no-install-recommends $missing
    fi
    # LiteRT's GPU accelerator (Dawn on Vulkan: the litert-gpu backends) needs Mesa's Vulkan driver from
    # bookworm-backports (25.x); Dawn refuses bookworm's own 22.3 ("No adapters found"). Same mirror as the
    # sources already configured.
    if grep -qs '^VERSION_CODENAME=bookworm' /etc/os-release && ! dpkg --compare-versions \
            "$(dpkg-query -W -f '${Version}' mesa-vulkan-drivers 2>/dev/null || echo 0)" ge 25; then
        mirror=$(grep -hsE '^(URIs:|deb )' /etc/apt/sources.list /etc/apt/sources.list.d/*.list \
                     /etc/apt/sources.list.d/*.sources | grep -oE 'https?://[^ ]+/debian/?( |$)' | head -n 1 | tr -d ' ' || true)
        if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
            echo "deb ${mirror:-http://deb.debian.org/debian} bookworm-backports main" > /etc/apt/sources.list.d/backports.list
        fi
        apt-get update -qq && apt-get install -y -qq --no-install-recommends -t bookworm-backports mesa-vulkan-drivers libvulkan1
    fi
fi
# Python packages, into whatever `python` is: an activated venv, or the machine's Python.
# torch first, by its exact pin: pip takes the CPU build that lies on this machine's disk (2.13.0+cpu; a bare
# `torch` would pull a CUDA build). That file's hash is not the index's for 2.13.0, so torch stays out of the
# hashed lock; --no-deps because the lock pins torch's own dependencies.
python -m pip install -q --no-deps torch==2.13.0
# then everything else at the versions the suite passed with, hash-checked (how to change a pin: requirements/lock.in)
python -m pip install -q --require-hashes -r requirements/lock.txt
# then the project itself: its dependencies are all in the lock; built with the lock's setuptools
python -m pip install -q --no-deps --no-build-isolation -e .
if [ "${CI:-}" = "true" ]; then
    # CI: a backend the README promises (tflite-runtime's venv, the arm64 root, PoCL) that cannot be set up fails
    # the run here
    blendbench setup-runtimes
    clinfo -l 2>/dev/null | grep -q "Platform" || { echo "error: no OpenCL platform after installing PoCL" >&2; exit 1; }
    # the GPU rows (LiteRT's GPU delegate on Vulkan) must run under CI: a Vulkan adapter Dawn accepts
    python -c "from harness.backends.litert_gpu import LiteRTGPUBackend as B; ok, why = B().available(); \
ok or print('error: litert-gpu:', why); raise SystemExit(0 if ok else 1)" >&2 || exit 1
else
    blendbench setup-runtimes || echo "warning: side runtimes not set up; their backends will be skipped"
fi
