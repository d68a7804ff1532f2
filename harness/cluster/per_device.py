"""The nightly's per-device steps: bench here or on the device hosts of a cluster, and the regression
check of each device against that device's own history (``harness.history.store.History(..., device=)``)."""
from __future__ import annotations

import sys
from pathlib import Path

from harness.history.store import History
from harness.machine import machine_line, same_machine
from harness.history.regression import NOISE_WINDOW, QUICK_FLOOR_PCT, compare


def check_plan(db, mode: str, run_id: str) -> tuple[int, int, dict]:
    """Tonight's accuracy-check plan: (the seed of tonight's subsets, from the run id; the full-check slot, the
    number of stored runs of this mode modulo ``FULL_CHECK_EVERY``; {(variant, backend, threads): the newest
    stored run whose row checked its whole sets})."""
    import zlib
    from harness.gate.row_checks import FULL_CHECK_EVERY
    seed = zlib.crc32(run_id.encode()) & 0x7FFFFFFF
    try:
        with History(db) as h:
            slot = len(h.runs(mode=mode)) % FULL_CHECK_EVERY
            last: dict = {}
            for run in h.recent(FULL_CHECK_EVERY, mode=mode):          # newest first
                for r in run["rows"]:
                    if r.get("accuracy_check") == "full":
                        last.setdefault((r.get("variant"), r.get("backend"), r.get("threads")),
                                        f"{run['run_id']} ({run['created']})")
    except Exception:     # noqa: BLE001 (no readable history: every row's first full check is tonight's)
        slot, last = 0, {}
    return seed, slot, last


def mark_full_checks(rows: list[dict], run_id: str, last: dict) -> None:
    """Each row says when its whole sets were last checked: tonight, a stored run, or not in the window."""
    from harness.gate.row_checks import FULL_CHECK_EVERY
    for r in rows:
        if r.get("accuracy_check") == "full":
            r["last_full_check"] = f"{run_id} (this run)"
        elif r.get("accuracy_check"):
            r["last_full_check"] = last.get((r.get("variant"), r.get("backend"), r.get("threads")),
                                            f"none in the last {FULL_CHECK_EVERY} stored runs")


def bench_step(args, out_dir: Path, devices: list[str], validation: dict | None, run_id: str = "") -> dict:
    """``run_bench`` here (rows named with this machine's device) or, with ``args.cluster``, one job per
    (device, variant, backend, threads) on the device hosts (``harness.cluster.jobs``)."""
    kw = {"backends": args.backends, "threads": tuple(args.threads), "quick": args.quick}
    if args.repeats:
        kw["repeats"] = args.repeats
    extra = {"op_profiles": args.op_profiles, "config": args.config, "eval_images": args.eval_images,
             "eval_data": args.eval_data, "checkpoint": args.checkpoint}
    if args.cluster:
        from harness.cluster.jobs import bench_on_cluster

        return bench_on_cluster(out_dir, devices, progress=lambda m: print(m, file=sys.stderr, flush=True),
                                bench_kw={k: v for k, v in extra.items() if v is not None}, **kw)
    from harness.timing.bench import run_bench

    # every row checks its own outputs (harness.gate.row_checks); on validate's samples, a row of the same file,
    # runtime and thread count as a validate check takes that worker's outputs (harness.gate.eval_cache)
    if validation and validation.get("n"):
        kw["n_eval"] = int(validation["n"])
    seed, slot, last = check_plan(args.db, "quick" if args.quick else "full", run_id)
    res = run_bench(out_dir, progress=True, check_seed=seed, full_slot=slot, **extra, **kw)
    mark_full_checks(res["rows"], run_id, last)
    for r in res["rows"]:
        r["device"] = devices[0]
    return res


def on_machine(runs: list[dict], machine: dict | None) -> tuple[list[dict], list[dict]]:
    """(the runs measured on ``machine``'s CPU, the others); ``machine`` None: all runs count."""
    if machine is None:
        return runs, []
    return ([r for r in runs if same_machine(r.get("machine"), machine)],
            [r for r in runs if not same_machine(r.get("machine"), machine)])


def compare_step(args, run_id: str, mode: str, rows: list[dict], devices: list[str], stored: bool,
                 machine: dict | None = None) -> dict:
    """The regression check of each device against its own last runs, merged: findings carry their device,
    the counts add up, the summary names each device (one device: that device's comparison as it is).
    ``machine`` (a local run's machine block): stored runs of another CPU are left out of the baseline and
    the noise window (a device name such as "this-machine" can be a new machine each night), and the
    summary says how many."""
    from harness.gate.bounds import load_thresholds

    per = {}
    with History(args.db) as h:
        for d in devices:
            window = max(NOISE_WINDOW, args.baseline_runs)
            runs, other = on_machine(h.recent(2 * window if machine else window, mode=mode, exclude=run_id,
                                              device=d), machine)
            base, noise = runs[:args.baseline_runs], runs[:window]
            per[d] = compare([r for r in rows if r.get("device") == d], base, load_thresholds(args.config),
                             alpha=args.alpha, noise_runs=noise, floor_pct=QUICK_FLOOR_PCT if mode == "quick" else 0.0)
            if other:
                per[d]["other_machine_runs"] = [r["run_id"] for r in other]
                per[d]["summary"] += (f" ({len(other)} stored run(s) of another machine left out, e.g. "
                                      f"{machine_line(other[0].get('machine'))}; this run: {machine_line(machine)})")
            for f in per[d]["findings"]:
                f["device"] = d
        if len(per) == 1:
            cmp_ = {**per[devices[0]], "device": devices[0]}
        else:
            cmp_ = {**per[devices[0]], "findings": [f for c in per.values() for f in c["findings"]],
                    "regressions": sum(c["regressions"] for c in per.values()),
                    "baseline_runs": {d: c["baseline_runs"] for d, c in per.items()},
                    "summary": "; ".join(f"{d}: {c['summary']}" for d, c in per.items()),
                    "per_device": {d: {k: c[k] for k in ("summary", "regressions", "baseline_runs", "common_mode")}
                                   for d, c in per.items()}}
        if stored:
            h.set_comparison(run_id, cmp_)
    return cmp_
