"""LiteRT's aarch64 build under qemu-user: a TFLite file's numbers on the XNNPACK kernels a phone's CPU runs.

The x86 rows (``litert``) check a file on XNNPACK's x86 kernels; a phone runs its ARM kernels, whose int8
arithmetic and requantization differ (the landmark int8-static file: up to 0.94 px between the two on the same
input). This backend runs the same ai-edge-litert release, built for aarch64, in the arm64 root that
``blendbench setup-runtimes --only arm64`` builds (``harness.backends.arm64_root``), under qemu-user with a
phone-CPU profile (``BLENDBENCH_ARM64_CPU``: cortex-a76 by default, cortex-a53, max). Its rows are gated like
any row (per output in its own units against the reference) and carry the difference to the x86 kernels on the
same file and samples (``kernel_diff``, into the row as ``x86_diff`` by the bench).

Accuracy only. Emulation is ~270x slower than native and says nothing about a phone's time: the bench records
what it timed as ``emulated_*`` fields with a label, never as the row's latency (``emulated_cpu``), and the
rows stay out of every frame budget (``emulated``). qemu's TCG plugins (instruction counts) are not built into
Debian's qemu-user-static 7.2, so no emulated instruction count is reported either. ``eval_n`` samples per set:
one landmark invoke takes ~0.7 s emulated, a blendshape one ~0.2 s.

numpy only at import time (the worker imports this module inside the emulated interpreter).
"""
from __future__ import annotations

import os
import platform
import numpy as np

from . import arm64_root
from ._tflite import TFLiteInterpreterBackend


class LiteRTArm64Backend(TFLiteInterpreterBackend):
    name = "litert-arm64"
    emulated = True            # harness.timing.budget: no frame budget from an emulated device
    emulated_cpu = True        # harness.timing.bench: what it timed is kept as emulated_*, not as latency
    eval_n = 8                 # held-out samples per set (harness.backends.base.samples_for)
    max_repeats = 1            # one timing repeat: its times are not a latency
    rotation_every = 7         # harness.timing.rotating_rows: each file once in 7 nightlies, one thread count
    timeout_scale = 10.0       # harness.workers.runner: the bench's per-worker timeout x10 (60 s quick: 600 s)
    latency_protocol = {"warmup_runs": 1, "warmup_s": 0.0, "min_runs": 1, "min_s": 0.0, "max_s": 5.0,
                        "block": 1, "slow_runs": 1, "slow_s": 0.0}
    warm_imports = ("numpy", "ai_edge_litert.interpreter")    # harness.workers.worker_server, emulated
    op_profile = None          # per-op times of an emulated CPU are no profile of a phone
    kernels_measured_on = "aarch64"
    x86_twin = "litert"        # the backend whose outputs on the same file give the row's x86_diff

    def __init__(self):
        super().__init__()
        self.cpu = arm64_root.cpu()
        host = platform.machine() != "aarch64"      # the parent: the worker's interpreter is the launcher
        self.python = (str(arm64_root.launcher(self.cpu)) if host and arm64_root.ready() and arm64_root.qemu()
                       else None)

    def version(self) -> str:
        return arm64_root.installed_version() or "not installed"

    def available(self) -> tuple[bool, str]:
        if platform.machine() == "aarch64":        # inside the emulated worker
            return True, ""
        if arm64_root.qemu() is None:
            return False, "qemu-user-static not installed (apt-get install qemu-user-static debootstrap)"
        if not arm64_root.ready():
            return False, "arm64 root not set up (run blendbench setup-runtimes --only arm64)"
        return True, ""

    def worker_setup(self) -> str:
        """In the worker: refuse to run anywhere but on the emulated aarch64 interpreter."""
        if platform.machine() != "aarch64":
            raise RuntimeError(f"litert-arm64 worker runs on {platform.machine()}, not aarch64: the launcher "
                               f"{self.python} does not start qemu")
        return f"aarch64 XNNPACK kernels, qemu-user QEMU_CPU={os.environ.get('QEMU_CPU', '?')}"

    def device_key(self) -> str:
        """Part of the kept outputs' key (``harness.gate.kept_outputs``): another CPU model, other outputs."""
        return f"qemu-user {self.cpu}"

    def kernels(self) -> str:
        return f"xnnpack-aarch64-{self.cpu}"

    def _interpreter_class(self):
        from ai_edge_litert.interpreter import Interpreter
        return Interpreter

    def profile(self) -> dict | None:
        prof = super().profile()
        if prof is not None:
            prof["machine"] = platform.machine()
            prof["qemu_cpu"] = os.environ.get("QEMU_CPU")
        return prof


def measured_on(row: dict, isa: str | None = None) -> str:
    """Where a row's numbers were computed: "aarch64 kernels (qemu cortex-a76)" for this backend's rows,
    "x86 kernels (<isa>)" for the other CPU engines' (the report's int8 verdicts say which)."""
    if row.get("backend") == LiteRTArm64Backend.name:
        return f"aarch64 kernels (qemu {row.get('qemu_cpu') or arm64_root.DEFAULT_CPU})"
    return f"x86 kernels ({isa})" if isa else "x86 kernels"


def kernel_diff(x86: dict, arm: dict) -> dict:
    """max |x86 - aarch64| per output over every set ({set: {output: (N, ...)}} each, the same samples), with
    the output's range on x86 (max - min) beside it: {output: {"max_abs", "range", "n"}} (pure)."""
    out: dict = {}
    for s in sorted(set(x86) & set(arm)):
        for name in sorted(set(x86[s]) & set(arm[s])):
            a = np.asarray(x86[s][name], dtype=np.float64)
            b = np.asarray(arm[s][name], dtype=np.float64)
            if a.shape != b.shape:
                raise ValueError(f"{name}: x86 {a.shape} vs aarch64 {b.shape}")
            e = out.setdefault(name, {"max_abs": 0.0, "lo": np.inf, "hi": -np.inf, "n": 0})
            e["max_abs"] = max(e["max_abs"], float(np.max(np.abs(a - b))) if a.size else 0.0)
            e["lo"], e["hi"] = min(e["lo"], float(a.min())), max(e["hi"], float(a.max()))
            e["n"] += int(a.shape[0])
    return {k: {"max_abs": v["max_abs"], "range": v["hi"] - v["lo"], "n": v["n"]} for k, v in out.items()}


def for_cpu(cpu_name: str) -> LiteRTArm64Backend:
    """The backend on another of qemu's CPU models (``arm64_root.CPUS``) than ``BLENDBENCH_ARM64_CPU``'s."""
    if cpu_name not in arm64_root.CPUS:
        raise ValueError(f"unknown CPU model {cpu_name!r}: one of {', '.join(arm64_root.CPUS)}")
    b = LiteRTArm64Backend()
    b.cpu = cpu_name
    b.python = str(arm64_root.launcher(cpu_name)) if b.python else None
    return b
