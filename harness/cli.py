"""The one entry point: ``blendbench <command>``.

Each command is a module in ``harness.commands`` with ``register(subparsers)``
(adds its parser, with help) and ``run(args) -> int``. Modules are imported
lazily so ``blendbench --help`` stays fast and one broken optional dependency
does not take down the other commands.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from models.errors import BadInput

COMMANDS = {
    "data": "Generate a synthetic landmark/blendshape dataset or benchmark the data engine.",
    "table1": "The paper's Table 1 (MNE lips/eyes/avg) on our data, paper numbers beside ours.",
    "train": "Train the blendshape model on streamed synthetic samples.",
    "ship": "Turn a training checkpoint into shipped weights + model card (json + md).",
    "eval": "Evaluate a blendshape checkpoint on held-out identities (MNE, MAE, rotation).",
    "fit": "Offline L-BFGS fit of blendshape coefficients (+ rigid pose) to landmarks.",
    "export": "Convert registered models to ONNX/TFLite fp32/fp16/int8 with a manifest.",
    "validate": "Check every exported variant on every runtime against torch fp32.",
    "setup-runtimes": "Create the side environments some backends need (tflite-runtime, the arm64 root).",
    "fetch-baselines": "Fetch MediaPipe's released landmark and blendshape models (baseline rows).",
    "import": "Import an ONNX/TFLite file of a task (checked against its contract) into an artifact folder.",
    "sensitivity": "Per-layer int8 sensitivity: one layer kept in float (or quantized alone), per-output errors.",
    "selftest": "Self-checks: the gate must fail mutated files; the regression check's power on stored runs.",
    "bench": "Measure latency and accuracy per model variant x backend x threads.",
    "arm64-diff": "Max |x86 - aarch64| per output of every TFLite file (LiteRT's aarch64 kernels, qemu-user).",
    "report": "Render report.md / report.html from a stored run.",
    "nightly": "export -> validate -> bench -> report -> history -> regression check.",
    "history": "Show (and plot) stored nightly runs and trends.",
    "count": "Instructions per invoke under valgrind (LiteRT / ONNX Runtime, 1 thread), stored and compared.",
    "compare": "Compare two releases: runs, report folders or artifact folders (benched together).",
    "release": "Tag, list and show named releases (files kept by sha256); A/B a folder against one.",
    "cluster": "Run a bench cluster head or a device host (Ray), or list the cluster's devices.",
    "run": "Image -> landmarks -> blendshapes: top scores and an overlay picture.",
    "versus-mediapipe": "Our default run path against MediaPipe's FaceLandmarker task, same pictures, one run.",
    "video-data": "Synthetic 30 FPS sequences with per-frame truth: npz + mp4 (or frames).",
    "video-bench": "Video loop on synthetic sequences: jitter, lag, accuracy, calibration per variant.",
}


# commands whose module name differs from the command (``import`` is a Python keyword)
MODULES = {"import": "import_model"}


def _command_module(name: str):
    return importlib.import_module(f"harness.commands.{MODULES.get(name, name.replace('-', '_'))}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="blendbench", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_ in COMMANDS.items():
        if only is None or name == only:
            try:
                _command_module(name).register(sub)
            except ImportError as e:
                sub.add_parser(name, help=f"{help_} [unavailable: {e}]")
        else:
            sub.add_parser(name, help=help_, add_help=False)
    return p


def one_line(msg: str) -> str:
    """The message on one line: line breaks (e.g. from a file name) shown as \\n."""
    return msg.replace("\r", "\\r").replace("\n", "\\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cmd = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(cmd if cmd in COMMANDS else None)
    try:
        args = parser.parse_args(argv)   # list options raise BadInput for a bad value
        if args.command is None:
            parser.print_help()
            return 0
        return int(_command_module(args.command).run(args) or 0)
    except (BadInput, FileNotFoundError) as e:
        print(f"error: {one_line(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
