"""A bench row: its keys, an empty one, its repeats pooled into it, the plain-text table of rows (pure)."""
from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from models.errors import BadInput

from harness.workers.worker import latency_stats

if TYPE_CHECKING:
    from harness.gate.accuracy import Artifact

# what a repeat measures; bumped when that changes, so stored rows of the old protocol are no latency baseline
# (harness.history.findings.drop_changed). 2: outputs of first-thread-count rows before any timing, p10 recorded;
# 3: LiteRT's int8 GEMMs on XNNPACK's VNNI kernels, AMX denied (harness.backends.xnnpack_amx)
TIMING_PROTOCOL = 3
ROW_KEYS = ("model", "variant", "format", "precision", "backend", "threads", "status", "reason",
            "p50_ms", "p90_ms", "p99_ms", "mean_ms", "std_ms", "min_ms", "n_runs", "load_ms", "peak_rss_mb",
            "loadavg_before", "loadavg_after", "mne_lips", "mne_eyes", "mne_avg", "mne_avg_noisy",
            "dmne", "dmne_noisy", "gflops", "device")


def empty_row(v: Artifact, backend: str, threads: int, status: str = "ok", reason: str = "") -> dict:
    """A row of ``v`` on ``backend`` x ``threads`` with every key of ``ROW_KEYS``, nothing measured yet."""
    r = dict.fromkeys(ROW_KEYS)
    r.update(model=v.model, variant=v.name, format=v.format, precision=v.precision, backend=backend,
             threads=threads, status=status, reason=reason, bytes=v.bytes, sha256=v.sha256, **v.row_fields())
    return r


def merge_latency(row: dict, reps: list[dict]) -> None:
    """Pool the repeats of one configuration into ``row`` (pure on its inputs). Every repeat gives the
    same number of timed runs (its first n, n = the fewest any repeat timed): a worker stops on time, so
    a slow repeat times fewer runs, and pooling all of them would lean the percentiles toward the fast
    repeats (docs/regression.md)."""
    n = min(len(r["latency"]["times_ms"]) for r in reps)
    times = [t for r in reps for t in r["latency"]["times_ms"][:n]]
    row.update(latency_stats(times))
    row.pop("max_ms", None)
    row["repeats"] = len(reps)
    row["runs_per_repeat"] = n
    row["repeat_p50_ms"] = [r["latency"]["p50_ms"] for r in reps]
    row["repeat_mean_ms"] = [r["latency"]["mean_ms"] for r in reps]
    # what the regression check compares (harness.history.regression.repeat_stat): a run preempted by other work on the
    # cores is slow, the fastest tenth of a repeat's runs is not (docs/regression.md)
    row["repeat_p10_ms"] = [float(np.percentile(r["latency"]["times_ms"], 10)) for r in reps]
    row["timing_protocol"] = TIMING_PROTOCOL
    row["load_ms"] = statistics.median(r["load_ms"] for r in reps)
    row["peak_rss_mb"] = max(r.get("peak_rss_mb") or 0.0 for r in reps)
    row["loadavg_before"] = reps[0]["loadavg_before"]
    row["loadavg_after"] = reps[-1]["loadavg_after"]
    row["backend_version"] = reps[0].get("version")
    bare = [t for r in reps if "bare" in r["latency"] for t in [r["latency"]["bare"]["p50_ms"]]]
    if bare:
        row["bare_p50_ms"] = statistics.median(bare)
        row["overhead_pct"] = statistics.median(r["latency"]["overhead_pct"] for r in reps
                                                if r["latency"].get("overhead_pct") is not None)


def format_rows(result: dict) -> str:
    """Plain-text table of bench rows (pure)."""
    def f(v, spec=".3f"):
        return "-" if v is None else format(v, spec)
    head = f"{'variant':34} {'backend':14} {'thr':>3} {'status':7} {'p50':>8} {'p90':>8} {'p99':>8} " \
           f"{'bare p50':>8} {'ovh%':>6} {'load':>7} {'rss MB':>7} {'MNE':>7} {'ΔMNE':>8}"
    lines = [head, "-" * len(head)]
    for r in result["rows"]:
        lines.append(f"{r['variant'][:34]:34} {r['backend'][:14]:14} {r['threads']:>3} {r['status']:7} "
                     f"{f(r['p50_ms']):>8} {f(r['p90_ms']):>8} {f(r['p99_ms']):>8} {f(r.get('bare_p50_ms')):>8} "
                     f"{f(r.get('overhead_pct'), '.1f'):>6} {f(r['load_ms'], '.1f'):>7} "
                     f"{f(r['peak_rss_mb'], '.0f'):>7} {f(r['mne_avg']):>7} {f(r['dmne'], '+.4f'):>8}")
        if r["reason"]:
            lines.append(f"    {r['reason']}")
    o = result["overhead"]["median_pct"]
    lines.append(f"times in ms; harness overhead vs bare engine loop (median over rows): "
                 f"{'-' if o is None else f'{o:.1f} %'}")
    return "\n".join(lines)


def entry_problem(root: Path, e: dict) -> str | None:
    """Why one manifest entry cannot be benchmarked (None if it can)."""
    from quantization.manifest import check_artifact_bytes, sha256_file
    path = root / str(e.get("path", ""))
    try:
        if not path.is_file():
            return f"{path}: artifact missing"
        if path.stat().st_size != e.get("bytes"):
            return f"{path}: {path.stat().st_size} bytes, manifest says {e.get('bytes')} (truncated or replaced)"
        if sha256_file(path) != e.get("sha256"):
            return f"{path}: sha256 does not match the manifest"
        check_artifact_bytes(path, e.get("format"), path.read_bytes())
    except BadInput as err:
        return str(err)
    return None


def bench_variants(artifact_dir: Path) -> tuple[list[Artifact], dict[str, str]]:
    """Variants of the manifest and {variant name: problem} for the broken ones.

    A manifest that passes ``load_manifest`` has no problems; otherwise each
    entry is checked on its own so one corrupt artifact becomes failed rows and
    the others still run. A missing or unreadable manifest raises BadInput."""
    from harness.gate.accuracy import manifest_variants
    from quantization.manifest import MANIFEST, load_manifest
    try:
        return manifest_variants(load_manifest(artifact_dir), artifact_dir), {}
    except BadInput as strict:
        try:
            raw = json.loads((Path(artifact_dir) / MANIFEST).read_text())
            entries = [e for e in raw["variants"] if isinstance(e, dict) and {"name", "model", "format",
                                                                               "precision", "path"} <= set(e)]
        except (OSError, ValueError, KeyError, TypeError):
            raise strict from None
        if not entries:
            raise strict from None
        problems = {e["name"]: p for e in entries if (p := entry_problem(Path(artifact_dir), e))}
        return manifest_variants({"variants": entries}, artifact_dir), problems
