"""What a backend whose runtime lives in a side venv (``harness.runtimes.SIDE_ENVS``) adds to its in-process
twin: its worker runs with the venv's interpreter, its version is the venv's, and it is available when the venv
is set up. Standard library only (imported inside the venv too)."""
from __future__ import annotations


class SideEnvRuntime:
    """Mixin before the in-process backend class: ``class B(SideEnvRuntime, OnnxRuntimeBackend): env = ...``."""

    env = None          # a harness.runtimes.SideEnv

    def __init__(self):
        super().__init__()
        self.python = str(self.env.python) if self.env.python.is_file() else None

    def version(self) -> str:
        return self.env.installed_version() or "not installed"

    def available(self) -> tuple[bool, str]:
        if not self.env.ready():
            return False, (f"{self.env.name} env not set up (run blendbench setup-runtimes "
                           f"--only {self.env.name})")
        return True, ""
