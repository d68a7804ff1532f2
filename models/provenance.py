"""What generated data depends on, as hashes: the project's source trees and the shared data folder."""
from __future__ import annotations

import hashlib
from pathlib import Path

from models.paths import REPO_ROOT, data_dir


def source_sha(*packages: str) -> str:
    """sha256 over the ``*.py`` files of the project's ``packages`` (folder names under the repository root)."""
    h = hashlib.sha256()
    for f in sorted(p for pkg in packages for p in REPO_ROOT.joinpath(pkg).rglob("*.py")):
        h.update(str(f.relative_to(REPO_ROOT)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def data_sha() -> str:
    """sha256 over the shared data folder's file names, sizes and modification times (not their bytes)."""
    root, h = data_dir(), hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        st = f.stat()
        h.update(f"{f.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    return h.hexdigest()
