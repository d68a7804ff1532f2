"""The held-out sets and their reference outputs, made once per process.

A nightly's validate step and its bench score the same samples (same model, n, seed) against the same
reference: rendering the landmark sets and running the torch reference again cost ~1 min of a quiet
nightly. Both go through here. Entries are kept in memory (the landmark sets are ~200 MB per 256-sample
set), a few at a time, and :func:`clear` drops them at the end of a run.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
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
    """``make()`` (the {set: EvalSet} of ``spec``, n, seed) the first time, the same object afterwards."""
    key = sets_key(spec, n, seed)
    if key in _SETS:
        _SETS.move_to_end(key)
        return _SETS[key][1]
    value = make()
    _remember(_SETS, key, (spec, value))
    return value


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
