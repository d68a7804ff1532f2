"""Two full nightlies of the same artifacts, row by row: the same rows, statuses, verdicts and accuracy metrics?

How the regrouped harness was checked against the code before it (docs/results.md, "The tree and its install"):
run ``blendbench nightly --out A --db H1 --reports R1`` at the old commit and ``--db H2 --reports R2`` at the new
one on the same artifact folder A, then ``python research/same_nightly.py R1 R2``. Latencies are left aside; the
artifacts' sha256 are compared (a re-export must be byte-identical), and so are validate's entries.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

ACCURACY = ("max_abs", "mean_abs", "cosine", "cosine_min", "mne_avg", "mne_avg_noisy", "dmne", "dmne_noisy",
            "coef_p99", "rot_p99_deg", "point_p99_px")


def _report(folder: Path) -> dict:
    found = sorted(folder.glob("2026*/report.json")) or sorted(folder.glob("*/report.json"))
    if not found:
        raise SystemExit(f"error: no <run-id>/report.json under {folder}")
    return json.loads(found[-1].read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path, help="reports folder of the first nightly")
    p.add_argument("after", type=Path, help="reports folder of the second nightly")
    args = p.parse_args(argv)
    a, b = _report(args.before), _report(args.after)
    key = lambda r: (r["variant"], r["backend"], r["threads"], r.get("device"))  # noqa: E731
    ra, rb = {key(r): r for r in a["rows"]}, {key(r): r for r in b["rows"]}
    print(f"rows: {len(ra)} / {len(rb)}; same keys: {ra.keys() == rb.keys()}")
    shared = [k for k in ra if k in rb]
    status = [(k, ra[k]["status"], rb[k]["status"], (rb[k].get("reason") or "")[:100]) for k in shared
              if ra[k]["status"] != rb[k]["status"]]
    metrics = [(k, f) for k in shared for f in ACCURACY if ra[k].get(f) != rb[k].get(f)]
    sha = [k for k in shared if ra[k].get("sha256") != rb[k].get("sha256")]
    print(f"status differences: {len(status)}")
    for d in status:
        print(f"  {d}")
    print(f"accuracy metric differences: {len(metrics)} (rows: {len({k for k, _ in metrics})})")
    print(f"artifact sha256 differences: {len(sha)}")
    va = {(e["name"], e["runtime"]): e for e in a["validation"]["variants"]}
    vb = {(e["name"], e["runtime"]): e for e in b["validation"]["variants"]}
    verdicts = [k for k in va if k in vb and va[k].get("passed") != vb[k].get("passed")]
    vm = [(k, f) for k in va if k in vb for f in (*ACCURACY, "dmne_clean") if va[k].get(f) != vb[k].get(f)]
    print(f"validate: {len(va)} / {len(vb)} entries; verdict differences {len(verdicts)}; metric differences {len(vm)}")
    return 0 if not (status or metrics or sha or verdicts or vm) and ra.keys() == rb.keys() else 1


if __name__ == "__main__":
    raise SystemExit(main())
