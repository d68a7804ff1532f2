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

# MediaPipe's own FaceLandmarker task (detector + mesh + blendshapes in its C++ graph), the same-run baseline of
# ``blendbench run --versus-mediapipe``: 0.10.21 is the last 0.10.x release, built against numpy 1.x
MEDIAPIPE_VERSION = "0.10.21"
MEDIAPIPE = SideEnv("mediapipe", ("numpy<2", f"mediapipe=={MEDIAPIPE_VERSION}"), "mediapipe")


def lock_pins(*dists: str) -> tuple[str, ...]:
    """``dist==version`` of each of ``dists`` as requirements/lock.txt pins it (a dist the lock lacks, or no
    lock beside the code, stays unpinned): a side venv of another release of a runtime gets the main
    environment's numpy, protobuf, ..., so an A/B of the two measures the runtime and nothing else."""
    try:
        text = (REPO_ROOT / "requirements" / "lock.txt").read_text()
    except OSError:
        text = ""
    norm = lambda s: s.lower().replace("_", "-").replace(".", "-")  # noqa: E731
    pins = {}
    for line in text.splitlines():
        name, sep, version = line.partition("==")
        if sep and not line.startswith((" ", "#")):
            pins[norm(name.strip())] = version.split()[0].rstrip("\\").strip()
    return tuple(f"{d}=={pins[norm(d)]}" if norm(d) in pins else d for d in dists)


# The release before each pinned runtime (requirements/lock.txt: onnxruntime 1.32.0, ai-edge-litert 2.3.0), for
# `blendbench compare --runtime onnxruntime==1.31.1` / `ai-edge-litert==2.2.0`: what the upgrade did to each
# variant. Each is the newest release below the pin with a cp311 manylinux x86_64 wheel on the index (21-24 MB
# wheels, ~165 MB per venv; both set up in 2.5 min on the loaded 2-core machine), with the lock's numpy and the
# runtime's other dependencies at the lock's pins.
ONNXRUNTIME_PREVIOUS_VERSION = "1.31.1"
LITERT_PREVIOUS_VERSION = "2.2.0"
ONNXRUNTIME_PREVIOUS = SideEnv(f"onnxruntime-{ONNXRUNTIME_PREVIOUS_VERSION}",
                               (*lock_pins("numpy", "protobuf", "flatbuffers", "packaging"),
                                f"onnxruntime=={ONNXRUNTIME_PREVIOUS_VERSION}"), "onnxruntime")
LITERT_PREVIOUS = SideEnv(f"ai-edge-litert-{LITERT_PREVIOUS_VERSION}",
                          (*lock_pins("numpy", "protobuf", "flatbuffers", "ml-dtypes", "backports-strenum", "tqdm",
                                      "typing-extensions"), f"ai-edge-litert=={LITERT_PREVIOUS_VERSION}"),
                          "ai-edge-litert")

SIDE_ENVS = {env.name: env for env in (TFLITE_RUNTIME, MEDIAPIPE, ONNXRUNTIME_PREVIOUS, LITERT_PREVIOUS)}
