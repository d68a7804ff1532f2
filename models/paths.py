"""Where the shared data lives: ``$BLENDBENCH_DATA`` or ``<repo>/../shared``."""
from __future__ import annotations

import os
from pathlib import Path

from models.errors import BadInput

REPO_ROOT = Path(__file__).resolve().parent.parent


def data_dir() -> Path:
    env = os.environ.get("BLENDBENCH_DATA")
    d = Path(env) if env else REPO_ROOT.parent / "shared"
    if not (d / "ict-facekit").is_dir() or not (d / "mediapipe-face").is_dir():
        raise BadInput(
            f"data dir {d}: expected ict-facekit/ and mediapipe-face/ inside "
            "(set BLENDBENCH_DATA to the folder that holds them)")
    return d
