"""A bench row's own outputs and what its accuracy was checked on.

A first-thread-count row takes validate's outputs (same file, runtime, threads and samples), kept ones (slow
engines, ``harness.gate.kept_outputs``) or a worker's own, before any row is timed. A row that may reuse
outputs (another thread count: the first one's; a slow engine: the kept ones) runs ``SUBSET_N`` samples per
set drawn with the night's seed in its first timing worker, after its timing, and reuses them only when
bit-identical there; on its full-check night (one in ``FULL_CHECK_EVERY``) a row runs its whole sets.
"""
from __future__ import annotations

from harness.gate import kept_outputs
from harness.timing import rotating_rows
from harness.gate.accuracy import measure
from harness.gate.eval_cache import measured_outputs
from harness.gate.row_checks import SUBSET_N, RowJob, identical, pick


def own_outputs(run, job: RowJob) -> None:
    """A first-thread-count row's outputs: validate's (same file, runtime, threads, samples), kept ones (slow
    engines), else a worker's, before any row is timed (no timed row beside accuracy jobs)."""
    row, v, b = job.row, job.v, job.b
    ref = run.ref_of(job)
    if ref is None:
        return
    done = measured_outputs(v, b.name, row["threads"], run.registry.spec(v.model), job.n, run.seed)
    if done is not None:
        job.outputs, job.source = done, "validate"
        return
    version = run.versions.get(b.name)
    if version and callable(getattr(b, "device_key", None)):
        version = f"{version}|{b.device_key()}"      # an OpenCL driver update must not reuse kept outputs
    keep = kept_outputs.Keep(run.artifact_dir, v, b, version, row["threads"], ref, run.lock)
    if not run.full_check(job) and (kept := keep.lookup()) is not None:
        job.pending = (keep, kept)      # checked in the row's first timing worker, after its timing
        with run.lock:
            run.step(f"{v.name} {b.name} t={row['threads']} outputs kept ({SUBSET_N} rerun after its timing)")
        return
    with run.lock:
        run.step(f"{v.name} {b.name} t={row['threads']} outputs")
    res, out = measure(v, b, ref["npz"], run.work, rotating_rows.timeout_for(run, v, b), row["threads"])
    if out is None:
        engine_failed(row, res)
    else:
        keep.store(out)
    job.outputs = out


def output_check(run, job: RowJob, rep: int) -> tuple[dict | None, dict | None, int | None]:
    """What the row's first timing worker also computes after its timing: (reference, base outputs to compare
    with, samples per set to run). First-thread rows with kept outputs check those; other thread counts check
    theirs against the first-thread row's, on ``SUBSET_N`` samples per set drawn with the night's seed; a row
    on its full-check night runs the whole sets."""
    if rep != 0 or not (job.row["threads"] != run.threads[0] or job.pending):
        return None, None, None
    ref = run.ref_of(job)
    if not ref:
        return None, None, None
    first = run.first_job(job)
    base = job.pending[1][0] if job.pending else (first.outputs if first is not None else None)
    if run.full_check(job):
        base = None
    idx = run.subset(job) if base is not None and SUBSET_N < job.n else None
    return ref, base, idx


def settle_outputs(run, job: RowJob, ref: dict, base, k, got) -> None:
    """The row's outputs after its check: the base ones when bit-identical on the subset, else the whole sets."""
    if k is not None and got is not None and identical(pick(base, k), got):
        job.outputs = base                  # the kept outputs, or the first-thread row's
        if job.pending:
            job.source, job.kept_at = "kept", job.pending[1][1]
        else:
            job.source = "subset"
        return
    # other numbers (or sets too small to cut): the whole sets, to be scored (and kept)
    if k is None:
        job.outputs = got
        if got is None:
            job.output_error = "the timing worker wrote no readable outputs"
    else:
        res, job.outputs = measure(job.v, job.b, ref["npz"], run.work, rotating_rows.timeout_for(run, job.v, job.b),
                                   job.row["threads"])
        if job.outputs is None:
            job.output_error = f"the whole-set worker failed: {res.get('reason', 'no reason given')}"[:300]
    if job.pending and job.outputs is not None:
        job.pending[0].store(job.outputs)


def accuracy_note(run, job: RowJob) -> None:
    """What the row's accuracy was checked on: its whole sets, or a subset drawn with the night's seed."""
    subset = f"{SUBSET_N} samples per set drawn with seed {run.check_seed}"
    job.row["check_seed"] = run.check_seed
    job.row["accuracy_check"] = "subset" if job.source in ("kept", "subset") else "full"
    if job.source == "validate":
        job.row["accuracy_note"] = "outputs from validate's worker (same file, runtime, thread count and samples)"
    elif job.source == "kept":
        job.row["accuracy_note"] = kept_outputs.note(job.kept_at)
    elif job.source == "subset":
        job.row["accuracy_note"] = (f"outputs on {subset} bit-identical to the {run.threads[0]}-thread row's: "
                                    f"its metrics reused")


def engine_failed(row: dict, res: dict) -> None:
    """A worker that did not finish: a failed row with the engine's reason and its error signature (what a
    known limit is matched on); an engine that says it cannot run the file is a failure too, until a limit
    names it."""
    from harness.gate.known_limits import signature
    row.update(status="failed", reason=res.get("unsupported") or res.get("reason", "failed"),
               engine_error=signature(res.get("error")))
