"""``blendbench setup-runtimes``: create the side venvs some backends need, and the arm64 root."""
from __future__ import annotations

import argparse
import os
import subprocess

from harness.runtimes import SIDE_ENVS

ARM64 = "arm64"     # harness.backends.arm64_root: the litert-arm64 backend's Debian arm64 root under qemu-user


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "setup-runtimes",
        help="Create the side environments some backends need (tflite-runtime, the arm64 root).",
        description="Create the venvs of backends that cannot share the main interpreter: "
                    "tflite-runtime 2.14.0 needs numpy<2, so it gets .cache/runtimes/tflite-runtime/ "
                    "(python -m venv; pip install 'numpy<2' tflite-runtime==2.14.0); and the arm64 root of "
                    "the litert-arm64 backend, .cache/runtimes/arm64/ (debootstrap --foreign of Debian bookworm "
                    "arm64, unpacked by the host's dpkg-deb; LiteRT's aarch64 wheel installed under qemu-user; "
                    "needs qemu-user-static and debootstrap, ~4 min); and the releases before the pinned "
                    "onnxruntime and ai-edge-litert (onnxruntime-1.31.1, ai-edge-litert-2.2.0: ~165 MB each, set "
                    "up by default; `blendbench compare --runtime` builds a missing one on first use). Idempotent: "
                    "an environment already in place is left alone unless --force. "
                    "Without --only it also fetches MediaPipe's released models (`blendbench fetch-baselines`). "
                    "The arm64 root is skipped with a reason where qemu-user-static or debootstrap is missing, "
                    "except under CI (CI=true), where a promised backend that cannot be set up fails.",
    )
    p.add_argument("--only", choices=sorted([*SIDE_ENVS, ARM64]), action="append",
                   help="set up only this environment (repeatable; default: all)")
    p.add_argument("--force", action="store_true", help="recreate the venv even if it is in place")


def _arm64(force: bool, asked: bool) -> bool:
    """Build the arm64 root; False on a failure that counts (asked for it by name, or CI)."""
    from harness.backends import arm64_root
    lacking = arm64_root.missing_tools()
    if lacking and not asked and os.environ.get("CI") != "true" and not arm64_root.ready():
        print(f"{ARM64}: skipped: {', '.join(lacking)} not installed (apt-get install qemu-user-static "
              f"debootstrap); the litert-arm64 rows will be skipped")
        return True
    try:
        arm64_root.setup(force=force)
    except (subprocess.CalledProcessError, RuntimeError, OSError, ValueError) as e:
        print(f"{ARM64}: setup failed: {e}")
        return False
    return True


def run(args: argparse.Namespace) -> int:
    failed = 0
    for name in args.only or sorted([*SIDE_ENVS, ARM64]):
        if name == ARM64:
            failed += not _arm64(args.force, asked=bool(args.only))
            continue
        try:
            SIDE_ENVS[name].setup(force=args.force)
        except (subprocess.CalledProcessError, RuntimeError, OSError) as e:
            print(f"{name}: setup failed: {e}")
            failed += 1
    if not args.only:
        from harness.imports.baselines import fetch
        found = fetch()   # MediaPipe's models: missing ones are skipped rows later, not a failed setup
        if not found.ok:
            print(f"mediapipe baselines: {found.reason}")
    return 1 if failed else 0
