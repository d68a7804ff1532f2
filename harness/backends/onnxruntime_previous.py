"""ONNX Runtime's release before the pinned one (``harness.runtimes.ONNXRUNTIME_PREVIOUS``), in its own venv.

The same runner as ``onnxruntime`` (CPU execution provider, the same session options), imported in the venv's
interpreter: what ``blendbench compare --runtime onnxruntime==1.31.1`` times and scores beside the current
release. Not in ``BACKENDS`` (a nightly does not bench it); the worker finds it by its import reference.
"""
from __future__ import annotations

from harness.runtimes import ONNXRUNTIME_PREVIOUS, ONNXRUNTIME_PREVIOUS_VERSION

from ._side_env import SideEnvRuntime
from .onnxruntime_backend import OnnxRuntimeBackend


class OnnxRuntimePreviousBackend(SideEnvRuntime, OnnxRuntimeBackend):
    env = ONNXRUNTIME_PREVIOUS
    name = f"onnxruntime=={ONNXRUNTIME_PREVIOUS_VERSION}"
    current = "onnxruntime"         # the in-process backend it is compared with
