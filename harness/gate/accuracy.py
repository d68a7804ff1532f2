"""Accuracy of variants vs the torch fp32 reference: measuring apart from comparing.

Measuring (:func:`measure`) runs every (variant × backend) in a worker on the
same held-out samples (``spec.eval_set(n, seed, noisy)``, clean and noisy) and
returns stored outputs. Comparing (:func:`output_metrics`) is a pure function of
those outputs: tensor diffs (max / mean abs over all outputs, cosine of the
coefficient vectors) and the task metric (MNE lips / eyes / avg via
``spec.score``, ΔMNE = variant − torch in percentage points).
"""
from __future__ import annotations

import dataclasses
import os
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from models.errors import BadInput

from harness.backends import BACKENDS
from harness.gate.output_metrics import EVAL_SETS, output_metrics
from harness.workers.runner import run_worker

# accuracy workers run at once (measuring outputs, never latency): one per core, at most two
PARALLEL_WORKERS = max(1, min(2, os.cpu_count() or 1))


@dataclass
class Artifact:
    """One runnable artifact (a manifest entry, or the torch reference)."""
    name: str
    model: str
    format: str
    precision: str
    path: str                      # file path, or model name / reference .pt for torch
    bytes: int | None = None
    inputs: list[str] | None = None
    outputs: list[str] | None = None
    adapter: dict | None = None             # imported files: their I/O mapped onto the task's (harness.backends.adapters)
    reference: dict | None = None           # imported files: what they are compared with (None: the task's fp32)
    compare_outputs: list[str] | None = None    # outputs that can be compared with the reference (None: all)
    release: str = "ours"                   # "ours" for exported variants; an import's --release label
    sha256: str | None = None                 # the artifact's (the row key carries it)
    checkpoint_sha256: str | None = None      # exported variants: the source checkpoint's, what their reference is
    checkpoint: str | None = None             # exported variants: the source checkpoint's recorded path

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def reference_name(self) -> str:
        return (self.reference or {}).get("name") or f"{self.model}.torch.fp32"

    def row_fields(self) -> dict:
        """What every row of this variant says besides its measurements."""
        return {"release": self.release, "reference": self.reference_name, "compared_outputs": self.compare_outputs,
                "adapter": (self.adapter or {}).get("name")}


def manifest_variants(manifest, artifact_dir: Path) -> list[Artifact]:
    """Variants of a loaded manifest (dict or object with ``variants``), paths made absolute."""
    entries = manifest["variants"] if isinstance(manifest, Mapping) else manifest.variants
    out = []
    for e in entries:
        d = e if isinstance(e, Mapping) else (dataclasses.asdict(e) if dataclasses.is_dataclass(e) else vars(e))
        path = Path(d["path"])
        ref = d.get("reference")
        if isinstance(ref, Mapping) and ref.get("path"):
            ref = {**ref, "path": str(Path(artifact_dir) / ref["path"])}
        out.append(Artifact(name=d["name"], model=d["model"], format=d["format"], precision=d["precision"],
                           path=str(path if path.is_absolute() else Path(artifact_dir) / path),
                           bytes=d.get("bytes"), sha256=d.get("sha256"),
                           checkpoint_sha256=d.get("source_checkpoint_sha256"), checkpoint=d.get("source_checkpoint"),
                           inputs=[_io_name(t) for t in d.get("inputs") or []] or None,
                           outputs=[_io_name(t) for t in d.get("outputs") or []] or None,
                           adapter=d.get("adapter"), reference=ref, compare_outputs=d.get("compare_outputs"),
                           release=d.get("release") or "ours"))
    return out


def select_models(variants: list[Artifact], patterns: Sequence[str], where) -> list[Artifact]:
    """The variants whose model matches one of ``patterns`` (globs); BadInput when none does."""
    import fnmatch
    keep = [v for v in variants if any(fnmatch.fnmatch(v.model, p) for p in patterns)]
    if not keep:
        have = sorted({v.model for v in variants})
        raise BadInput(f"--models {','.join(patterns)}: no variant of {where} is of these models (has: {', '.join(have)})")
    return keep


def reference_key(v: Artifact, models: "Models | None" = None) -> tuple:
    """Artifacts with the same key share one reference run (exported ones: the same source checkpoint)."""
    ref = v.reference or {"kind": "task"}
    kind = ref.get("kind", "task")
    if kind == "self":
        return (v.model, "self", v.path)
    if kind == "task" and models is not None:
        src = models.source(v)          # one checkpoint is one reference, wherever its path was recorded
        return (v.model, kind, src.sha256 if src.sha256 is not None else src.path)
    return (v.model, kind, ref.get("path"))


def reference_label(v: Artifact, models: "Models") -> str:
    """What a row of ``v`` says its reference is: the source checkpoint (exported) or the import's named one."""
    if v.reference is None:
        return models.source(v).label()
    return v.reference_name


def _io_name(t) -> str:
    return t["name"] if isinstance(t, Mapping) else getattr(t, "name", t)


class Models:
    """Model specs by name: the registry, or injected specs (tests). The torch
    reference always reaches its worker as a pickled module written here from
    the variant's source checkpoint (``harness.gate.reference``; ``checkpoint``: a file
    given by the user to look at first), so an injected spec runs like a registered one."""

    def __init__(self, models: Mapping | None = None, checkpoint: str | Path | None = None):
        self._given = dict(models or {})
        self._cache: dict = {}
        self._sources: dict = {}
        self.checkpoint = checkpoint

    def spec(self, name: str):
        if name in self._given:
            return self._given[name]
        if name not in self._cache:
            from models.registry import get_model
            self._cache[name] = get_model(name)
        return self._cache[name]

    def source(self, v: Artifact):
        """The ``harness.gate.reference.Reference`` of an exported variant: the checkpoint whose sha256 its
        manifest entry records (BadInput when no file has it)."""
        from harness.gate.reference import resolve
        if v.reference is not None:          # an import naming the task: the model's shipped weights
            return self._shipped(self.spec(v.model))
        key = (v.model, v.checkpoint_sha256, v.checkpoint)
        if key not in self._sources:
            self._sources[key] = resolve(self.spec(v.model), v.checkpoint_sha256, v.checkpoint, self.checkpoint,
                                         v.name)
        return self._sources[key]

    def reference(self, name: str, workdir: Path, of: Artifact | None = None) -> Artifact:
        """The reference run of model ``name``: for an exported variant ``of``, torch fp32 of the
        checkpoint it was exported from (``source``; without ``of``, the shipped weights); for an
        imported one, what it names (a checkpoint in torch, another file or itself on the primary runtime)."""
        from harness.backends.torch_backend import write_reference
        spec = self.spec(name)
        ref = (of.reference if of is not None else None) or {"kind": "task"}
        io = {"inputs": [t.name for t in spec.inputs], "outputs": [t.name for t in spec.outputs]}
        if ref["kind"] == "task":
            src = self.source(of) if of is not None else self._shipped(spec)
            path = Path(workdir) / f"{name}.{(src.sha256 or 'build')[:12]}.torch.pt"
            if not path.is_file():
                write_reference(spec, path, src.path)
            return Artifact(name=f"{name}.torch.fp32", model=name, format="torch", precision="fp32", path=str(path),
                           sha256=src.sha256, checkpoint_sha256=src.sha256,
                           checkpoint=str(src.path) if src.path else None, **io)
        if ref["kind"] == "checkpoint":
            path = Path(workdir) / f"{name}.ref-{ref['sha256'][:12]}.torch.pt"
            if not path.is_file():
                write_reference(spec, path, Path(ref["path"]))
            return Artifact(name=ref.get("name") or f"{name}.torch.fp32", model=name, format="torch",
                           precision="fp32", path=str(path), **io)
        if ref["kind"] == "self":
            return dataclasses.replace(of, name=f"{of.name} (reference)", reference=None)
        adapter = ref.get("adapter")
        outs = [o["task"] for o in adapter["outputs"]] if adapter else io["outputs"]
        return Artifact(name=ref.get("name") or Path(ref["path"]).name, model=name, format=ref["format"],
                       precision="?", path=ref["path"], inputs=io["inputs"], outputs=outs, adapter=adapter)

    @staticmethod
    def _shipped(spec):
        from harness.gate.reference import Reference
        from quantization.manifest import sha256_file
        w = spec.weights
        return Reference(spec.name, sha256_file(w), w) if w is not None and Path(w).is_file() \
            else Reference(spec.name, None, None)


def eval_sets(spec, n: int, seed: int) -> dict:
    """The held-out sets every variant and backend sees: {"clean": EvalSet, "noisy": EvalSet} (made once per
    process, ``harness.gate.eval_cache``)."""
    from harness.gate import eval_cache
    return eval_cache.sets(spec, n, seed, lambda: {s: spec.eval_set(n, seed, s == "noisy") for s in EVAL_SETS})


def write_eval_npz(sets: dict, workdir: Path, model: str) -> dict[str, Path]:
    paths = {}
    for s, es in sets.items():
        p = Path(workdir) / f"{model}.eval-{s}.npz"
        np.savez(p, **{k: np.ascontiguousarray(v, dtype=np.float32) for k, v in es.inputs.items()})
        paths[s] = p
    return paths


def measure(variant: Artifact, backend, eval_npz: dict[str, Path], workdir: Path, timeout: float,
            threads: int = 1) -> tuple[dict, dict[str, dict[str, np.ndarray]] | None]:
    """Run ``variant`` on ``backend`` (instance) over the stored eval inputs.
    Returns (worker result, {set: {output: (N, ...)}}) — outputs None on failure."""
    workdir = Path(workdir)
    tag = uuid.uuid4().hex[:8]      # two measurements of one file on one runtime may run at once (other n)
    dsts = {s: workdir / f"out-{variant.name}-{backend.name}-{s}-{tag}.npz" for s in eval_npz}
    job = {"artifact": variant.path, "threads": threads, "inputs": variant.inputs, "outputs": variant.outputs,
           "adapter": variant.adapter, "run": [[str(eval_npz[s]), str(dsts[s])] for s in eval_npz]}
    res = run_worker(backend, job, timeout=timeout, workdir=workdir)
    if res.get("status") != "ok":
        return res, None
    outs = {}
    for s, p in dsts.items():
        with np.load(p) as z:
            outs[s] = {k: z[k] for k in z.files}
        p.unlink()
    return res, outs


def evaluate_variants(variants: list[Artifact], backend_names, models: Models, n: int, seed: int, workdir: Path,
             timeout: float, on_step: Callable[[str], None] | None = None,
             include_reference: bool = False, runtimes_for: Callable | None = None,
             run_check: Callable | None = None) -> list[dict]:
    """Measure then compare every variant on every backend (names or classes)
    that loads its format; each variant's reference is run first (the model's torch fp32, or
    what an imported variant names: ``Models.reference``), once per distinct reference.

    Returns one dict per (variant, backend): the variant's fields, "backend",
    "backend_version", "status" (ok/skipped/failed), "reason" and the
    :func:`output_metrics` metrics (None when not ok). With ``include_reference``
    the torch reference's own row (zero diffs, its MNE) comes first per model.
    ``runtimes_for(fmt, backend_names) -> [class]`` picks the backends per
    format (default ``harness.backends.backends_for``). ``run_check(row, v, backend, npz, n, workdir, timeout, step)
    -> (worker result, outputs)`` instead of one worker over the whole sets (validate's kept outputs)."""
    from harness.gate import eval_cache
    from harness.backends import backends_for
    runtimes_for = runtimes_for or backends_for
    workdir = Path(workdir)
    step = on_step or (lambda _msg: None)
    plan = _EvalPlan(variants, backend_names, models, n, seed, workdir, timeout, step, runtimes_for)
    rows, todo = plan.rows(include_reference)

    def run(job):
        row, v, b, spec, _sets, npz, _ref, m = job
        if run_check is not None:
            res, out = run_check(row, v, b, npz, m, workdir, timeout, step)
        else:
            step(f"{v.name} on {b.name}")
            res, out = measure(v, b, npz, workdir, timeout)
        if out is not None:
            eval_cache.remember_outputs(v, b.name, 1, spec, m, seed, out)
        return res, out

    with ThreadPoolExecutor(max(1, min(PARALLEL_WORKERS, len(todo)))) as pool:
        for (row, v, _b, spec, sets, _npz, ref_out, _m), (res, out) in zip(todo, pool.map(run, todo)):
            if out is None:
                row.update(status="failed", reason=res.get("reason", ""))
                continue
            try:
                row.update(status="ok", reason="", metrics=output_metrics(spec, sets, ref_out, out, v.compare_outputs),
                           io_mapping=res.get("io_mapping"))
            except (KeyError, ValueError) as e:
                row.update(status="failed", reason=f"outputs do not match the model: {e}")
    return rows


class _EvalPlan:
    """:func:`evaluate_variants`' references (one run per distinct reference and sample count, two at a time:
    accuracy is not timed) and its rows, before any variant runs."""

    def __init__(self, variants, backend_names, models, n, seed, workdir, timeout, step, runtimes_for):
        from harness.backends import PRIMARY
        from harness.backends.base import samples_for
        self.backend_names, self.models, self.n, self.step = backend_names, models, n, step
        self.runtimes_for = runtimes_for
        self.groups: dict[tuple, list[Artifact]] = {}
        for v in variants:
            self.groups.setdefault(reference_key(v, models), []).append(v)
        self.sets_of: dict[tuple, tuple] = {}
        self.refs: dict[tuple, tuple] = {}
        ref_runs: list[tuple] = []          # (reference key, samples per set): one reference run each
        for key, vs in self.groups.items():
            model = vs[0].model
            spec = models.spec(model)
            ref_v = models.reference(model, workdir, of=vs[0])
            self.refs[key] = (spec, ref_v, "torch" if ref_v.format == "torch" else PRIMARY[ref_v.format])
            for m in {n, *(samples_for(cls, n) for v in vs for cls in runtimes_for(v.format, backend_names))}:
                if (model, m) not in self.sets_of:
                    sets = eval_sets(spec, m, seed)
                    self.sets_of[(model, m)] = (sets, write_eval_npz(sets, workdir, model if m == n else f"{model}-n{m}"))
                ref_runs.append((key, m))

        def run_ref(key_m):
            (key, m), (spec, ref_v, ref_backend) = key_m, self.refs[key_m[0]]
            step(f"{ref_v.name} on {ref_backend}" + ("" if m == n else f" ({m} samples)"))
            npz = self.sets_of[(self.groups[key][0].model, m)][1]
            return _measure_reference(ref_v, BACKENDS[ref_backend](), npz, workdir, timeout, (spec, m, seed))

        with ThreadPoolExecutor(max(1, min(PARALLEL_WORKERS, len(ref_runs)))) as pool:
            self.ref_results = dict(zip(ref_runs, pool.map(run_ref, ref_runs)))

    def rows(self, include_reference: bool) -> tuple[list[dict], list[tuple]]:
        """(every row, the jobs of the rows still to run): the reference's own row first per model when asked,
        then each variant x runtime (skipped: runtime missing; failed: its reference failed)."""
        from harness.backends.base import samples_for
        rows: list[dict] = []
        todo: list[tuple] = []
        for key, vs in self.groups.items():
            spec, ref_v, ref_backend = self.refs[key]
            sets, _npz = self.sets_of[(vs[0].model, self.n)]
            ref_res, ref_out = self.ref_results[(key, self.n)]
            label = reference_label(vs[0], self.models)
            if include_reference and key[1] == "task":
                rows.append(_reference_row(ref_v, ref_res, ref_out, label, spec, sets))
            for v in vs:
                for cls in self.runtimes_for(v.format, self.backend_names):
                    b = cls()
                    m = samples_for(cls, self.n)
                    sets, npz = self.sets_of[(v.model, m)]
                    ref_res, ref_out = self.ref_results[(key, m)]
                    row = {**v.to_dict(), **v.row_fields(), "backend": b.name, "metrics": None, "reference": label}
                    if m != self.n:
                        row["n"] = m
                    ok, why = b.available()
                    if not ok:
                        rows.append({**row, "status": "skipped", "reason": f"skipped: {why}", "backend_version": None})
                        self.step(f"{v.name} on {b.name} (skipped)")
                        continue
                    row["backend_version"] = b.version()
                    if ref_out is None:
                        rows.append({**row, "status": "failed",
                                     "reason": f"reference {ref_v.name} on {ref_backend} failed: {ref_res.get('reason')}"})
                        continue
                    rows.append(row)
                    todo.append((row, v, b, spec, sets, npz, ref_out, m))
        return rows, todo


def _reference_row(ref_v: Artifact, ref_res: dict, ref_out, label: str, spec, sets) -> dict:
    """The torch reference's own row: zero diffs and its MNE (or why it failed)."""
    row = {**ref_v.to_dict(), **ref_v.row_fields(), "backend": "torch", "backend_version": ref_res.get("version"),
           "io_mapping": ref_res.get("io_mapping"), "reference": label}
    if ref_out is None:
        return {**row, "status": "failed", "reason": ref_res.get("reason", ""), "metrics": None}
    return {**row, "status": "ok", "reason": "", "metrics": output_metrics(spec, sets, ref_out, ref_out)}


def _measure_reference(ref_v: Artifact, backend, npz, workdir, timeout, sets_of: tuple):
    """The reference's outputs on the sets of ``sets_of`` = (spec, n, seed), run once per process
    (``harness.gate.eval_cache``: validate and bench share them)."""
    from harness.gate import eval_cache
    ok, why = backend.available()
    if not ok:
        return {"status": "failed", "reason": f"{backend.name} is not available: {why}"}, None
    return eval_cache.reference_outputs(ref_v, backend.name, *sets_of,
                                        lambda: measure(ref_v, backend, npz, workdir, timeout))
