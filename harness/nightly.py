"""The nightly: export -> baselines (MediaPipe's models imported beside ours) -> validate -> bench -> roofline/budget -> report -> store -> compare.

Every step runs even when an earlier one failed where it still can (a failed export leaves nothing to validate
or bench); each step's outcome and error are recorded in the report, which is always written. :func:`run_nightly`
holds the nightly lock, removes what a killed run left behind and runs the steps with its temp files in a
scratch folder; :func:`run_summary` turns the result into the one-line summary and exit status
(``harness.exitcodes``: 0 clean; 1 a regression against the history; 3 a gate failure: a failed step, a variant
that failed validation or a bench row that failed; 3 wins over 1). ``blendbench nightly`` wraps the two.
"""
from __future__ import annotations

import contextlib
from collections import Counter
import dataclasses
import os
import shutil
import tempfile
import time
import traceback
from pathlib import Path

from harness.imports.baselines import NAMES as BASELINE_NAMES, RELEASE, import_into, skipped_rows
from harness.history.store import DEFAULT_DB, History, nightly_lock
from harness.history.counts import STEP as COUNTS_STEP, merge_counts, nightly_counts, counts_skip_reason as counts_skip
from harness.imports.ratios import baseline_ratios, pipeline_ratios
from harness.progress import stamp
from harness.cluster.per_device import bench_step, compare_step
from harness.history.regression import DEFAULT_ALPHA, DEFAULT_K

DEFAULT_MODELS = ("landmarks", "blendshapes", "detector")
# held-out samples per set of validate and of every bench row (a slow engine's rows: min(this, its eval_n)); --quick
# 64: with 16 the int8 files missed their p99 bounds (coef p99 0.054-0.084 > 0.05), bounds set for 256
FULL_N, QUICK_N = 256, 64
SCRATCH = ".nightly-tmp"


@dataclasses.dataclass
class NightlyOptions:
    """What to run; the defaults are ``blendbench nightly``'s."""
    quick: bool = False
    out: str = "artifacts"
    db: str = str(DEFAULT_DB)
    reports: str = "reports"
    models: list[str] = dataclasses.field(default_factory=lambda: list(DEFAULT_MODELS))
    backends: list[str] | None = None
    threads: list[int] | None = None  # None: 1 and 2; 1 with --quick (a smoke run: every backend, one thread count)
    repeats: int | None = None
    device: str | None = None
    baseline_runs: int = DEFAULT_K
    alpha: float = DEFAULT_ALPHA
    variants: str = "*"
    lock_wait: float = 10.0
    baselines: bool = True          # MediaPipe's released models as baseline rows (harness.imports.baselines)
    op_profiles: bool | None = None  # per-op profiles in the bench (None: the bench's default, not with quick)
    config: str | None = None       # thresholds TOML for validate, bench and the regression check
    eval_images: str | None = None  # labelled landmark images (harness.gate.labelled)
    eval_data: str | None = None    # labelled blendshape data (.npz)
    cluster: str | None = None      # Ray address: bench on the device hosts of this cluster
    devices: list[str] | None = None  # with cluster: these devices (default: every device in it)
    checkpoint: str | None = None   # one model's weights instead of the shipped ones (export, and the reference)
    release_baseline: str | None = None  # the release the A/B step compares with (None: the newest tagged)
    budget: str | None = None       # the full nightly's time budget ("10m"; "0": none): harness.timing.rotation
    command: str = "nightly"        # recorded in the report's "args", as the CLI's namespace had it

    @classmethod
    def from_namespace(cls, ns) -> "NightlyOptions":
        return cls(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)})

    def record(self) -> dict:
        return dataclasses.asdict(self)


class StepLog:
    """Runs named steps, recording status, time and the error of each."""

    def __init__(self, console):
        self.records: list[dict] = []
        self.console = console

    def run(self, name: str, fn, *, skip_reason: str | None = None):
        if skip_reason:
            self.records.append({"name": name, "status": "skipped", "seconds": 0.0, "error": skip_reason})
            self.console.print(f"[yellow][{stamp()}] - {name}: skipped ({skip_reason})[/]")
            return None
        self.console.print(f"[bold][{stamp()}] > {name}[/]")
        t0 = time.perf_counter()
        try:
            out = fn()
        except Exception as e:  # a step's failure is data: record it, go on
            secs = time.perf_counter() - t0
            err = f"{type(e).__name__}: {e}".splitlines()[0][:500]
            self.records.append({"name": name, "status": "failed", "seconds": round(secs, 2), "error": err,
                                 "traceback": traceback.format_exc(limit=8)})
            self.console.print(f"[red][{stamp()}]   {name} failed after {secs:.1f} s: {err}[/]")
            return None
        secs = time.perf_counter() - t0
        self.records.append({"name": name, "status": "ok", "seconds": round(secs, 2)})
        self.console.print(f"[{stamp()}]   {name} ok ({secs:.1f} s)")
        return out

    def mark(self, name: str, status: str, detail: str) -> None:
        rec = next(r for r in self.records if r["name"] == name)
        rec["status"], rec["detail"] = status, detail
        self.console.print(f"[red]  {name}: {status}: {detail}[/]")

    def failed(self) -> list[str]:
        return [r["name"] for r in self.records if r["status"] == "failed"]


def roofline_step(out_dir: Path, manifest: dict, rows: list[dict], threads) -> dict:
    from harness.timing.roofline import annotate, measure_peak, variant_costs

    costs = variant_costs(out_dir, manifest)
    peak = measure_peak(tuple(threads))
    annotate(rows, costs, peak)
    return {"peak": peak, "costs": costs}


def budget_step(rows: list[dict], devices: list[str] | str | None) -> tuple[list[dict], dict]:
    """The frame budget of each device's rows against that device's profile (``devices``: the run's devices,
    or one profile name / None for the default profile; a row without a device name is the first's)."""
    from harness.timing.budget import budget_entries, device_profile, pipelines
    from harness.stages import stage_task
    from harness.pipeline import measure_pre_post_ms

    if not isinstance(devices, list):
        devices = [device_profile(devices).name]
    # app-side work per frame: from landmarks for the blendshape model alone; from the camera frame
    # (crop, scale to [0, 1]) for a pipeline that starts at the landmark model; measured here, where the
    # nightly runs (a device host times the models only)
    measured = {"landmarks": measure_pre_post_ms("landmarks"), "image": measure_pre_post_ms("image")}
    pre_post = {p: measured["image" if stage_task(stages[0]) in ("landmarks", "detector") else "landmarks"]
                for p, stages in pipelines().items()}
    if "video" in pre_post:
        from harness.video.bench import video_pre_post
        pre_post["video"] = video_pre_post(pre_post["video"])
    entries = []
    for d in devices:
        mine = [r for r in rows if (r["device"] if isinstance(r.get("device"), str) else devices[0]) == d]
        entries += budget_entries(mine, device_profile(d), {p: m["p90_ms"] for p, m in pre_post.items()})
    return entries, {"pre_post": pre_post, "device": ", ".join(devices)}


def artifact_steps(args: NightlyOptions, out_dir: Path, steps: "StepLog") -> tuple:
    """The export and baselines steps: (manifest, why there are no artifacts or None, the models with a
    MediaPipe baseline, what the baselines step imported)."""
    def export():
        from quantization.export import export_all

        # an artifact built from the same weights, code, calibration and converters is kept (exports are
        # deterministic): the step's detail says how many. --quick builds the same files as the full run
        # (calibration is part of the artifact, not of the protocol): a quick run checks what ships
        return export_all(out_dir, args.models, checkpoint=args.checkpoint,
                          variants=args.variants, progress=True, reuse=True)

    manifest = steps.run("export", export)
    no_artifacts = None if manifest else "export failed"
    if manifest and manifest.get("reused"):
        steps.records[-1]["detail"] = (f"{len(manifest['reused'])} of {len(manifest['variants'])} artifacts "
                                       f"reused (same weights, code, calibration and converters)")
    tasks = [m for m in args.models if m in BASELINE_NAMES]

    def baselines():
        from quantization.manifest import load_manifest
        got = import_into(out_dir, tasks)
        return got, (load_manifest(out_dir) if got["imported"] else manifest)

    base = steps.run("baselines", baselines, skip_reason=no_artifacts or (
        None if args.baselines and tasks else "--no-baselines" if tasks else "no model with a MediaPipe baseline"))
    base_info = base[0] if base else {"imported": [], "reason": "", "licence": None}
    if base:
        manifest = base[1]
        if base_info["reason"]:
            steps.mark("baselines", "skipped", base_info["reason"])
    return manifest, no_artifacts, tasks, base_info


def tonight_plan(args: NightlyOptions, mode: str, devices: list[str]):
    """Tonight's rotation (``harness.timing.rotation``) from the stored nights of this mode and device."""
    from harness.timing.rotation import DEFAULT_BUDGET_S, HISTORY_NIGHTS, parse_budget, past_plans, plan_night
    budget = parse_budget(args.budget) if args.budget is not None else DEFAULT_BUDGET_S
    try:
        with History(args.db) as h:
            runs = h.runs(mode=mode, limit=HISTORY_NIGHTS, device=devices[0])
    except Exception:   # noqa: BLE001 (no readable history: a first night)
        runs = []
    return plan_night(budget, past_plans(runs), mode)


def plan_line(plan) -> str:
    ran = [n for n, it in plan.items.items() if it["runs"]]
    rot = [n for n, it in plan.items.items() if not it["runs"]]
    budget = f"budget {plan.budget_s:.0f} s, estimate {plan.estimate_s():.0f} s" if plan.budget_s else "no budget"
    return (f"{budget}{' (first night)' if plan.first_night else ''}; runs: {', '.join(ran) or 'none'}; "
            f"rotated: {', '.join(rot) or 'none'}")


def validate_step(args: NightlyOptions, out_dir: Path, steps, no_artifacts: str | None, run_id: str = "") -> dict | None:
    """The validate step: every variant against torch fp32 on every runtime; failed when a gating check fails.
    Kept outputs stand on a bit-identical subset (the bench's seed and slot: ``harness.gate.validate.kept_run``)."""
    def validate():
        from harness.cluster.per_device import check_plan
        from harness.gate.validate import validate_dir
        seed, slot, _ = check_plan(args.db, "quick" if args.quick else "full", run_id)
        return validate_dir(out_dir, n=QUICK_N if args.quick else FULL_N, backends=args.backends, progress=True,
                            config=args.config, checkpoint=args.checkpoint, keep={"seed": seed, "slot": slot})

    validation = steps.run("validate", validate, skip_reason=no_artifacts)
    if validation is not None and not validation.get("passed"):
        checks = validation.get("variants", [])
        bad = [v for v in checks if v.get("passed") is False and v.get("gating", True)]
        steps.mark("validate", "failed", f"validation failed for {len(bad)} of {len(checks)} variant checks")
    return validation


def run_steps(args: NightlyOptions, console, devices: list[str]) -> dict:
    from harness.report.write import build_report, new_run_id, update_report, write_report

    out_dir, mode = Path(args.out), "quick" if args.quick else "full"
    run_id = new_run_id()
    steps = StepLog(console)
    console.print(f"[bold]nightly {run_id}[/] ({mode}) models={' '.join(args.models)} -> {out_dir}")

    plan = tonight_plan(args, mode, devices)
    console.print(f"plan: {plan_line(plan)}")
    if not plan.runs("op-profiles") and not args.op_profiles:
        args = dataclasses.replace(args, op_profiles=False)
    manifest, no_artifacts, tasks, base_info = artifact_steps(args, out_dir, steps)
    if manifest and len(manifest.get("reused") or []) < len(manifest.get("variants") or []):
        n = len(manifest["variants"])
        plan.once.append(f"exports: {n - len(manifest.get('reused') or [])} of {n} artifacts built "
                         f"(kept for the next nights while weights, code, calibration and converters stay)")

    validation = validate_step(args, out_dir, steps, no_artifacts, run_id)
    bench_res = steps.run("bench", lambda: bench_step(args, out_dir, devices, validation, run_id), skip_reason=no_artifacts)
    rows = (bench_res or {}).get("rows", [])
    from harness.release.step import ab_skip, ab_step
    release_ab = steps.run("release A/B", lambda: ab_step(out_dir, rows, args.release_baseline, args.threads,
                                                          args.backends), skip_reason=no_artifacts or
                           ab_skip(args.release_baseline, args.cluster))
    if bench_res is not None and base_info["reason"]:
        for d in devices:
            rows += [{**r, "device": d} for r in skipped_rows(tasks, args.backends, args.threads, base_info["reason"])]
    no_roof = ("cluster run: the peak belongs to each device host, not measured there" if args.cluster else
               None if manifest and rows else "no bench rows")
    roof = steps.run("roofline", lambda: roofline_step(out_dir, manifest, rows, args.threads), skip_reason=no_roof)
    budget = steps.run("budget", lambda: budget_step(rows, devices), skip_reason=None if rows else "no bench rows")
    budget_list, budget_info = budget if budget else ([], {})
    lost = [r for r in rows if r.get("status") == "lost"]
    if lost:
        steps.mark("bench", "failed", f"{len(lost)} row(s) lost: {lost[0]['reason']}")
    from harness.video.bench import nightly_step as video_step, skip_reason as video_skip
    video = steps.run("video", lambda: video_step(out_dir, args.quick),
                      skip_reason=no_artifacts or video_skip(manifest) or plan.skip_reason("video"))
    plan.settle(steps.records, rows)
    report = build_report(bench_res, run_id=run_id, manifest=manifest, budget=budget_list, roofline=roof,
                          validation=validation, steps=steps.records, mode=mode, device=", ".join(devices),
                          extra={"budget_info": budget_info, "args": args.record(), "baselines": base_info,
                                 "devices": devices, "cluster": (bench_res or {}).get("cluster"),
                                 "baseline_ratios": baseline_ratios(rows, RELEASE),
                                 "pipeline_ratios": pipeline_ratios(budget_list, RELEASE), "video": video,
                                 "release_ab": release_ab,
                                 "plan": plan.record()})
    run_dir = steps.run("report", lambda: write_report(report, args.reports))
    if run_dir is None:
        raise SystemExit(f"nightly {run_id}: could not write the report: {steps.records[-1].get('error')}")

    def store():
        with History(args.db) as h:
            h.store_run(report, run_dir / "report.json")
        return True

    stored = steps.run("store", store)

    here = None if args.cluster else report.get("machine")
    comparison = steps.run("compare", lambda: compare_step(args, run_id, mode, rows, devices, bool(stored), here))
    counts = steps.run("instructions", lambda: nightly_counts(args.db, out_dir, manifest, run_id, devices[0],
                                                              log=lambda m: console.print(m, markup=False)),
                       skip_reason=counts_skip(args.quick, manifest) or plan.skip_reason(COUNTS_STEP))
    plan.note(COUNTS_STEP, seconds=steps.records[-1]["seconds"], ran=counts is not None)
    if counts and comparison:
        comparison = merge_counts(args.db, run_id, comparison, counts)
    report = update_report(run_dir, steps=steps.records, comparison=comparison, instructions=counts,
                           plan=plan.record())
    return {"run_dir": run_dir, "report": report, "validation": validation, "comparison": comparison,
            "failed_steps": steps.failed()}


def clean_stale(out_dir: Path, reports_dir: Path) -> list[Path]:
    """What a killed nightly left behind: temp files of atomic writes in the artifact and report
    folders, and the previous nightly's scratch folder. Call with the nightly lock held."""
    from models.atomic import remove_stale_temp_files

    gone = remove_stale_temp_files(out_dir) if out_dir.is_dir() else []
    if reports_dir.is_dir():
        for p in [*reports_dir.glob(".*.tmp*"), *reports_dir.glob("*/.*.tmp*")]:
            if p.is_file() or p.is_symlink():
                p.unlink(missing_ok=True)
                gone.append(p)
    scratch = reports_dir / SCRATCH
    if scratch.exists():
        shutil.rmtree(scratch, ignore_errors=True)
        gone.append(scratch)
    return gone


@contextlib.contextmanager
def scratch_dir(reports_dir: Path):
    """Temp files of this nightly (its own and its workers', via TMPDIR) in ``<reports>/.nightly-tmp``,
    so a kill -9 leaves them where the next nightly finds and removes them."""
    scratch = reports_dir / SCRATCH
    scratch.mkdir(parents=True, exist_ok=True)
    saved_env, saved_dir = os.environ.get("TMPDIR"), tempfile.tempdir
    os.environ["TMPDIR"], tempfile.tempdir = str(scratch.resolve()), str(scratch.resolve())
    try:
        yield scratch
    finally:
        tempfile.tempdir = saved_dir
        if saved_env is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = saved_env
        shutil.rmtree(scratch, ignore_errors=True)


def run_nightly(opts: NightlyOptions, console) -> dict:
    """The whole nightly under its lock: ``{"run_dir", "report", "validation", "comparison",
    "failed_steps", "cleaned", "seconds"}``."""
    t0 = time.perf_counter()
    opts = dataclasses.replace(opts, threads=opts.threads or ([1] if opts.quick else [1, 2]))
    with contextlib.ExitStack() as stack:
        if opts.cluster:
            from harness.cluster.jobs import connect, disconnect, pick_devices

            connect(opts.cluster)
            stack.callback(disconnect)
            devices = pick_devices(opts.devices)
            console.print(f"cluster {opts.cluster}: devices {', '.join(devices)}")
        else:
            from harness.timing.budget import device_profile

            devices = [device_profile(opts.device).name]
        # SQLite: the history's file lock; PostgreSQL: the report folder's and one per device
        stack.enter_context(nightly_lock(opts.db, wait_s=opts.lock_wait, devices=devices, reports=opts.reports))
        gone = clean_stale(Path(opts.out), Path(opts.reports))
        if gone:
            console.print(f"[yellow]removed {len(gone)} leftover(s) of an interrupted run: "
                          f"{', '.join(p.name for p in gone[:3])}{' ...' if len(gone) > 3 else ''}[/]")
        from harness.gate import eval_cache
        stack.callback(eval_cache.clear)    # the held-out sets and outputs validate and bench shared
        with scratch_dir(Path(opts.reports)):
            res = run_steps(opts, console, devices)
    res["cleaned"], res["seconds"] = gone, time.perf_counter() - t0
    return res


def run_summary(res: dict) -> tuple[str, int]:
    """The one-line summary of a :func:`run_nightly` result and the exit status."""
    from harness.exitcodes import CLEAN, GATE_FAILURE, REGRESSION
    from harness.report.write import failure_summary

    rep, cmp_ = res["report"], res["comparison"]
    problems, gate = [], False
    if res["failed_steps"]:
        problems.append("failed steps: " + ", ".join(res["failed_steps"]))
        gate = True
    failed_rows = sum(r.get("status") == "failed" for r in rep.get("rows", []))
    if failed_rows:
        problems.append(f"{failed_rows} row(s) failed (not known engine limits)")
        gate = True
    if cmp_ and cmp_["regressions"]:
        problems.append(cmp_["summary"])
    from harness.release.step import ab_problem
    if ab_problem(rep):             # a shipped file SLOWER than its counterpart in the baseline release
        problems.append(ab_problem(rep))
    rows_note = failure_summary(rep)
    word = "FAIL" if problems else "OK"
    detail = "; ".join(problems) if problems else (cmp_["summary"] if cmp_ else "not compared")
    from harness.gate.coverage import coverage, coverage_text
    cov = coverage(rep.get("rows", []))
    line = (f"{coverage_text(cov)}: nightly {rep['run_id']}: {word} - {detail}; {rows_note}; "
            f"{res['seconds']:.0f} s; report {res['run_dir'] / 'report.html'}")
    return line, GATE_FAILURE if gate else REGRESSION if problems else CLEAN


def json_verdict(res: dict, line: str, status: int) -> dict:
    """The ``nightly --json`` document."""
    rep, cmp_ = res["report"], res["comparison"] or {}
    return {"run_id": rep["run_id"], "status": "FAIL" if status else "OK", "exit_code": status, "summary": line,
            "failed_steps": res["failed_steps"], "regressions": cmp_.get("regressions"),
            "comparison": cmp_.get("summary"), "rows": dict(Counter(r.get("status") for r in rep["rows"])),
            "baselines": rep.get("baselines"), "baseline_ratios": rep.get("baseline_ratios"),
            "pipeline_ratios": rep.get("pipeline_ratios"), "seconds": round(res["seconds"], 1),
            "report": str(res["run_dir"] / "report.json"), "coverage": _coverage(rep)}


def _coverage(rep: dict) -> dict:
    from harness.gate.coverage import coverage
    cov = coverage(rep.get("rows", []))
    return {**cov, "missing": cov["missing"][:200]}
