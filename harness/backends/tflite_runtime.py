"""tflite-runtime 2.14.0 (the design card's package) in its own numpy<2 venv.

The package is not importable in the main environment (numpy 2); the harness
runs this backend's worker with ``python`` = the venv's interpreter, which
``blendbench setup-runtimes`` creates under ``.cache/runtimes/tflite-runtime/``.
Its default op resolver applies XNNPACK to float models, like LiteRT's.
"""
from __future__ import annotations

import importlib.util

from harness.runtimes import TFLITE_RUNTIME

from ._tflite import TFLiteInterpreterBackend


class TFLiteRuntimeBackend(TFLiteInterpreterBackend):
    name = "tflite-runtime"
    # at 2 threads its second thread spin-waits for a core: 113 s for 15 rows of a full nightly on 2 cores, for
    # a secondary runtime; those rows rotate (each file once in 3 nightlies, harness.timing.rotating_rows)
    threads_every = 3
    warm_imports = ("numpy", "tflite_runtime.interpreter")    # harness.workers.worker_server, in the venv's interpreter

    def __init__(self):
        super().__init__()
        self.python = str(TFLITE_RUNTIME.python) if TFLITE_RUNTIME.python.is_file() else None

    op_profile = None   # the prefix models need ai_edge_litert's flatbuffer tools, which its venv lacks

    def version(self) -> str:
        return TFLITE_RUNTIME.installed_version() or "not installed"

    def available(self) -> tuple[bool, str]:
        if importlib.util.find_spec("tflite_runtime") is not None:   # running inside the venv
            return True, ""
        if not TFLITE_RUNTIME.ready():
            return False, "tflite-runtime env not set up (run blendbench setup-runtimes)"
        return True, ""

    def _interpreter_class(self):
        from tflite_runtime.interpreter import Interpreter
        return Interpreter
