"""Side environments for backends that cannot live in the main interpreter.

tflite-runtime 2.14.0 (the last release, 2023) is built against numpy 1.x, so it
gets its own venv under the project-local ``.cache/runtimes/tflite-runtime/``
(gitignored). ``BLENDBENCH_RUNTIMES_DIR`` moves the parent folder. The harness
runs that backend's worker with the venv's interpreter; the venv holds only
numpy<2 and tflite-runtime (no torch): the worker imports nothing else.

Standard library only: the tflite-runtime backend imports this module inside
the venv.
"""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]

TFLITE_RUNTIME_VERSION = "2.14.0"
TFLITE_RUNTIME_REQUIREMENTS = ("numpy<2", f"tflite-runtime=={TFLITE_RUNTIME_VERSION}")


def runtimes_dir() -> Path:
    return Path(os.environ.get("BLENDBENCH_RUNTIMES_DIR") or REPO_ROOT / ".cache" / "runtimes")


@dataclass(frozen=True)
class SideEnv:
    """A venv holding one backend's packages."""
    name: str
    requirements: tuple[str, ...]
    probe: str          # distribution whose presence means "set up"

    @property
    def root(self) -> Path:
        return runtimes_dir() / self.name

    @property
    def python(self) -> Path:
        return self.root / "bin" / "python"

    def installed_version(self, dist: str | None = None) -> str | None:
        """Version of ``dist`` (default: the probe) in the venv, read from its
        dist-info folder (no interpreter started); None if absent."""
        want = (dist or self.probe).replace("-", "_").lower()
        for site in self.root.glob("lib/python*/site-packages"):
            for info in site.glob("*.dist-info"):
                name, _, version = info.name[: -len(".dist-info")].partition("-")
                if name.lower() == want:
                    return version
        return None

    def ready(self) -> bool:
        return self.python.is_file() and self.installed_version() is not None

    def setup(self, force: bool = False, log=print) -> bool:
        """Create the venv and install the requirements; idempotent.
        Returns True if something was done, False if it was already in place."""
        if self.ready() and not force:
            log(f"{self.name}: already set up at {self.root} "
                f"({self.probe} {self.installed_version()}, numpy {self.installed_version('numpy')})")
            return False
        if force or not self.python.is_file():
            log(f"{self.name}: creating venv {self.root}")
            self.root.parent.mkdir(parents=True, exist_ok=True)
            args = [sys.executable, "-m", "venv"] + (["--clear"] if force else []) + [str(self.root)]
            subprocess.run(args, check=True)
        log(f"{self.name}: pip install {' '.join(self.requirements)}")
        subprocess.run([str(self.python), "-m", "pip", "install", "-q", *self.requirements], check=True)
        if not self.ready():
            raise RuntimeError(f"{self.name}: {self.probe} is still missing from {self.root} after pip install")
        log(f"{self.name}: ready ({self.probe} {self.installed_version()}, "
            f"numpy {self.installed_version('numpy')}) -> {self.python}")
        return True


TFLITE_RUNTIME = SideEnv("tflite-runtime", TFLITE_RUNTIME_REQUIREMENTS, "tflite-runtime")

SIDE_ENVS = {env.name: env for env in (TFLITE_RUNTIME,)}
