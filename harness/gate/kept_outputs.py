"""A slow engine's held-out outputs, kept beside the artifacts from one bench to the next.

An OpenCL engine on PoCL takes 25-140 ms a sample: its two 64-sample sets cost 80-95 s of every nightly
(both OpenCL engines, all their files), for outputs that are the same bits night after night as long as the
file, the engine and the inputs are. The bench keeps them here, keyed by the file's sha256, the backend and
its version (with the OpenCL device and driver version for OpenCL engines), the thread count and the sha256 of the input arrays; the next run reruns only the first
``SUBSET_N`` samples of each set drawn with the night's seed (in the row's first timing worker, after its
timing) and takes the kept
outputs when those come out bit-identical (a changed
driver, device or kernel cache shows there), else it runs the whole sets again. Entries older than
``KEEP_DAYS`` are not used (and removed), so every file's sets are run in full at least weekly.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np

DIRNAME = "kept_outputs"          # under the artifact directory, beside manifest.json
KEEP_DAYS = 7.0


def inputs_sha256(npz: dict) -> str:
    """sha256 over the arrays (names, dtypes, shapes, bytes) of the held-out input files {set: path}; the
    files' own bytes carry zip timestamps, the arrays do not."""
    h = hashlib.sha256()
    for s in sorted(npz):
        with np.load(npz[s]) as z:
            for name in sorted(z.files):
                a = np.ascontiguousarray(z[name])
                h.update(f"{s}/{name}/{a.dtype.str}/{a.shape}".encode())
                h.update(a.tobytes())
    return h.hexdigest()


def _key(file_sha: str, backend: str, version: str, threads: int, inputs_sha: str) -> str:
    text = json.dumps([file_sha, backend, version, int(threads), inputs_sha])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _path(artifact_dir: Path, key: str) -> Path:
    return Path(artifact_dir) / DIRNAME / f"{key}.npz"


def read_entry(artifact_dir: Path, file_sha: str | None, backend: str, version: str | None, threads: int,
               inputs_sha: str) -> tuple[dict, float] | None:
    """({set: {output: array}}, when it was stored) or None (no entry, too old, unreadable, no sha256)."""
    if not file_sha or not version:
        return None
    p = _path(artifact_dir, _key(file_sha, backend, version, threads, inputs_sha))
    try:
        stored = p.stat().st_mtime
    except OSError:
        return None
    if (time.time() - stored) / 86400.0 > KEEP_DAYS:
        p.unlink(missing_ok=True)
        return None
    try:
        out: dict = {}
        with np.load(p) as z:
            for name in z.files:
                s, k = name.split("/", 1)
                out.setdefault(s, {})[k] = z[name]
        return out, stored
    except (OSError, ValueError, KeyError):
        return None


def write_entry(artifact_dir: Path, file_sha: str | None, backend: str, version: str | None, threads: int,
                inputs_sha: str, outputs: dict) -> None:
    """Keep ``outputs`` ({set: {output: array}}); a file without sha256 or a backend without version is not
    kept. Written to a temporary name and renamed, so a killed run leaves no half file."""
    if not file_sha or not version or not outputs:
        return
    p = _path(artifact_dir, _key(file_sha, backend, version, threads, inputs_sha))
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp.npz")
    np.savez(tmp, **{f"{s}/{k}": a for s, o in outputs.items() for k, a in o.items()})
    tmp.replace(p)


def note(when: float) -> str:
    """The row's ``accuracy_note`` when its outputs were kept from the run at ``when`` (epoch seconds)."""
    from harness.gate.row_checks import SUBSET_N
    return (f"outputs kept from {time.strftime('%Y-%m-%d %H:%M', time.gmtime(when))} UTC (same file, engine "
            f"version, device, threads and inputs; {SUBSET_N} samples per set drawn with tonight's seed rerun "
            f"bit-identical; "
            f"harness.gate.kept_outputs)")


class Keep:
    """One bench row's kept outputs, for a slow engine only (a backend with ``eval_n``; the others are
    fast enough to run their sets every time): ``lookup`` gives (kept outputs, when stored) or None; the bench
    reruns ``SUBSET_N`` samples per set (the night's seed) in the row's first timing worker and takes them when those
    come out bit-identical; ``store`` keeps a full run's."""

    def __init__(self, artifact_dir: Path, variant, backend, version: str | None, threads: int, ref: dict, lock,
                 any_engine: bool = False):
        self.dir, self.ref, self.lock = Path(artifact_dir), ref, lock
        self.key = (variant.sha256, backend.name, version, int(threads))
        self.slow = any_engine or bool(getattr(backend, "eval_n", None))

    def _inputs(self) -> str:
        with self.lock:         # rows of one reference share it: hashed once
            if "inputs_sha" not in self.ref:
                self.ref["inputs_sha"] = inputs_sha256(self.ref["npz"])
            return self.ref["inputs_sha"]

    def lookup(self) -> tuple[dict, float] | None:
        return read_entry(self.dir, *self.key, self._inputs()) if self.slow else None

    def store(self, outputs: dict) -> None:
        if self.slow:
            write_entry(self.dir, *self.key, self._inputs(), outputs)
