"""LiteRT (``ai-edge-litert``): the TFLite interpreter with its default XNNPACK delegate.

Its workers run XNNPACK's AVX512-VNNI int8 kernels, not the AMX ones (``harness.backends.xnnpack_amx``:
AMX loses to fp32 on this model's narrow layers, and no phone has it); ``BLENDBENCH_XNNPACK_AMX=1`` keeps AMX.
"""
from __future__ import annotations

import importlib.metadata
import importlib.util

from ._tflite import TFLiteInterpreterBackend


class LiteRTBackend(TFLiteInterpreterBackend):
    name = "litert"
    python = None
    warm_imports = ("numpy", "ai_edge_litert.interpreter")    # harness.workers.worker_server

    def worker_setup(self) -> str:
        from harness.backends.xnnpack_amx import amx_allowed, deny_amx
        if amx_allowed():
            return "AMX allowed"
        return "AMX denied" if deny_amx() else "AMX not deniable here: XNNPACK's default int8 kernels"

    def kernels(self) -> str:
        """Which int8 kernels its workers run (part of the per-op profile cache key)."""
        from harness.backends.xnnpack_amx import int8_kernels
        return int8_kernels()

    def version(self) -> str:
        return importlib.metadata.version("ai-edge-litert")

    def available(self) -> tuple[bool, str]:
        if importlib.util.find_spec("ai_edge_litert") is None:
            return False, "ai-edge-litert not installed (pip install ai-edge-litert)"
        return True, ""

    def _interpreter_class(self):
        from ai_edge_litert.interpreter import Interpreter
        return Interpreter
