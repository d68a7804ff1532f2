"""LiteRT's (``ai-edge-litert``) release before the pinned one (``harness.runtimes.LITERT_PREVIOUS``), in its
own venv.

The same runner as ``litert`` (TFLite interpreter, default XNNPACK delegate, the same int8 kernel setting),
imported in the venv's interpreter: what ``blendbench compare --runtime ai-edge-litert==2.2.0`` times and scores
beside the current release. Not in ``BACKENDS`` (a nightly does not bench it); the worker finds it by its import
reference.
"""
from __future__ import annotations

from harness.runtimes import LITERT_PREVIOUS, LITERT_PREVIOUS_VERSION

from ._side_env import SideEnvRuntime
from .litert import LiteRTBackend


class LiteRTPreviousBackend(SideEnvRuntime, LiteRTBackend):
    env = LITERT_PREVIOUS
    name = f"litert=={LITERT_PREVIOUS_VERSION}"
    current = "litert"              # the in-process backend it is compared with
