"""LiteRT (``ai-edge-litert``): the TFLite interpreter with its default XNNPACK delegate."""
from __future__ import annotations

import importlib.metadata
import importlib.util

from ._tflite import TFLiteInterpreterBackend


class LiteRTBackend(TFLiteInterpreterBackend):
    name = "litert"
    python = None
    warm_imports = ("numpy", "ai_edge_litert.interpreter")    # harness.worker_server

    def version(self) -> str:
        return importlib.metadata.version("ai-edge-litert")

    def available(self) -> tuple[bool, str]:
        if importlib.util.find_spec("ai_edge_litert") is None:
            return False, "ai-edge-litert not installed (pip install ai-edge-litert)"
        return True, ""

    def _interpreter_class(self):
        from ai_edge_litert.interpreter import Interpreter
        return Interpreter
