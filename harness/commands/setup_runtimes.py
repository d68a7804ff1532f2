"""``blendbench setup-runtimes``: create the side venvs some backends need."""
from __future__ import annotations

import argparse
import subprocess

from harness.runtimes import SIDE_ENVS


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "setup-runtimes",
        help="Create the side environments some backends need (tflite-runtime).",
        description="Create the venvs of backends that cannot share the main interpreter: "
                    "tflite-runtime 2.14.0 needs numpy<2, so it gets .cache/runtimes/tflite-runtime/ "
                    "(python -m venv; pip install 'numpy<2' tflite-runtime==2.14.0). Idempotent: "
                    "an environment already in place is left alone unless --force. "
                    "Without --only it also fetches MediaPipe's released models (`blendbench fetch-baselines`).",
    )
    p.add_argument("--only", choices=sorted(SIDE_ENVS), action="append",
                   help="set up only this environment (repeatable; default: all)")
    p.add_argument("--force", action="store_true", help="recreate the venv even if it is in place")


def run(args: argparse.Namespace) -> int:
    failed = 0
    for name in args.only or sorted(SIDE_ENVS):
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
