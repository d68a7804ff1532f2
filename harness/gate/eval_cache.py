"""The held-out sets and their reference outputs, made once per process.

A nightly's validate step and its bench score the same samples (same model, n, seed) against the same
reference: rendering the landmark sets and running the torch reference again cost ~1 min of a quiet
nightly. Both go through here. Entries are kept in memory (the landmark sets are ~200 MB per 256-sample
set), a few at a time, and :func:`clear` drops them at the end of a run. A registered model's sets are
also kept on disk from one run to the next (``.cache/eval_sets``, keyed by the models/ source, the shared
data and the rendering libraries' versions), as they are the same samples night after night.
"""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import threading
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import Callable

MAX_ENTRIES = 12
_SETS: OrderedDict = OrderedDict()
_REFS: OrderedDict = OrderedDict()
_LOCK = threading.Lock()      # validate runs two workers at once


def _remember(store: OrderedDict, key, value) -> None:
    _remember_n(store, key, value, MAX_ENTRIES)


def sets_key(spec, n: int, seed: int) -> tuple:
    """The registry makes a new spec per lookup; what makes the samples is its ``eval_set`` function (the
    same object for the same registered model, held by the key, so never a reused id)."""
    return (getattr(spec, "name", None), getattr(spec, "eval_set", spec), int(n), int(seed))


def sets(spec, n: int, seed: int, make: Callable[[], dict]) -> dict:
    """``make()`` (the {set: EvalSet} of ``spec``, n, seed) the first time, the same object afterwards; a
    registered model's sets also come from the disk cache (:func:`disk_path`) when it holds them."""
    key = sets_key(spec, n, seed)
    if key in _SETS:
        _SETS.move_to_end(key)
        return _SETS[key][1]
    path = disk_path(spec, n, seed)
    value = _read(path) if path else None
    if value is None:
        value = make()
        if path:
            _write(path, value)
    _remember(_SETS, key, (spec, value))
    return value


# ---- held-out sets on disk: rendering them costs ~30 s of a nightly (256 landmark + detector samples a set)
DISK = Path(__file__).resolve().parents[2] / ".cache" / "eval_sets"
DISK_ENV = "BLENDBENCH_EVAL_CACHE"      # "0": never read or write it


@lru_cache(maxsize=1)
def _provenance() -> str:
    """What a registered model's held-out samples depend on: models/ source, the shared data, the libraries
    that render and draw them."""
    import cv2
    import numpy
    import torch

    from models.provenance import data_sha, source_sha
    return json.dumps([source_sha("models"), data_sha(), numpy.__version__, torch.__version__, cv2.__version__,
                       _version("scikit-image"), _version("matplotlib")])


def _version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def disk_path(spec, n: int, seed: int) -> Path | None:
    """Where the sets of (spec, n, seed) are kept, or None: only a model whose ``eval_set`` is the project's
    own code (under models/) is kept, keyed by :func:`_provenance`."""
    make = getattr(spec, "eval_set", None)
    if os.environ.get(DISK_ENV) == "0" or not getattr(make, "__module__", "").startswith("models."):
        return None
    text = json.dumps([spec.name, make.__module__, make.__qualname__, int(n), int(seed), _provenance()])
    return DISK / f"{spec.name}-n{int(n)}-s{int(seed)}-{hashlib.sha256(text.encode()).hexdigest()[:16]}.pkl"


def _read(path: Path) -> dict | None:
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError):
        return None


def _write(path: Path, value: dict) -> None:
    """Atomically, and without the entries of (model, n, seed) an older source made (their key differs)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        for old in path.parent.glob(path.name.rsplit("-", 1)[0] + "-*.pkl"):
            old.unlink(missing_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)
    except OSError:
        pass            # a read-only checkout renders every time


def _artifact_id(ref_v) -> tuple:
    if ref_v.sha256:
        return ("sha256", ref_v.sha256)
    p = Path(str(ref_v.path))
    st = p.stat() if p.is_file() else None
    return ("path", str(p.resolve()) if st else str(p), st.st_size if st else None, st.st_mtime_ns if st else None)


def reference_outputs(ref_v, backend_name: str, spec, n: int, seed: int, compute: Callable[[], tuple]) -> tuple:
    """(worker result, outputs) of the reference ``ref_v`` on ``backend_name`` over the sets of ``spec``, n,
    seed: ``compute()`` the first time, the stored outputs afterwards (a failed run is never stored)."""
    key = (ref_v.format, *_artifact_id(ref_v), backend_name, sets_key(spec, n, seed))
    if key in _REFS:
        _REFS.move_to_end(key)
        return _REFS[key]
    res, out = compute()
    if out is not None:
        _remember(_REFS, key, (res, out))
        # the reference ran at 1 thread: these are also the outputs of its own bench row at 1 thread
        remember_outputs(ref_v, backend_name, 1, spec, n, seed, out)
    return res, out




_OUTPUTS: OrderedDict = OrderedDict()
MAX_OUTPUTS = 256      # a few MB each at most (478 landmarks x 512 samples)


def _outputs_key(v, backend_name: str, threads: int, spec, n: int, seed: int) -> tuple:
    return (*_artifact_id(v), backend_name, int(threads), sets_key(spec, n, seed))


def remember_outputs(v, backend_name: str, threads: int, spec, n: int, seed: int, outputs: dict) -> None:
    """What ``v`` gave on ``backend_name`` x ``threads`` over the sets of (spec, n, seed), measured by a worker
    that ran exactly that: the bench's row of the same configuration takes them instead of running again."""
    _remember_n(_OUTPUTS, _outputs_key(v, backend_name, threads, spec, n, seed), outputs, MAX_OUTPUTS)


def measured_outputs(v, backend_name: str, threads: int, spec, n: int, seed: int) -> dict | None:
    return _OUTPUTS.get(_outputs_key(v, backend_name, threads, spec, n, seed))


def _remember_n(store: OrderedDict, key, value, limit: int) -> None:
    with _LOCK:
        store[key] = value
        store.move_to_end(key)
        while len(store) > limit:
            store.popitem(last=False)


def clear() -> None:
    for store in (_SETS, _REFS, _OUTPUTS):
        store.clear()
