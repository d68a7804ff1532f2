"""The regression check's findings besides latency (``harness.history.regression.compare`` builds on them):
status changes, rows of another artifact sha256, accuracy worse than the newest stored row. Pure."""
from __future__ import annotations

# row field -> the bound (harness/gate/thresholds.toml) that scales its tolerated worsening
TRACKED = {"mne_avg": "dmne_clean", "mne_avg_noisy": "dmne_noisy", "dmne": "dmne_clean",
           "dmne_noisy": "dmne_noisy", "coef_p99": "coef_p99", "rot_p99_deg": "rot_p99_deg",
           "point_p99_px": "point_p99_px"}
ACCURACY_SLACK = 0.2     # worse than the baseline by > 20 % of the bound: flagged
SCORE_FIELDS = ("mne_avg", "mne_avg_noisy", "dmne", "dmne_noisy")   # the score's "avg" (MNE, or the detector's AP)


def row_key(r: dict) -> tuple:
    return (r["model"], r["variant"], r["backend"], int(r["threads"]))


def same_artifact(a: dict, b: dict) -> bool:
    """Same file (sha256), or a row stored before the sha256 was recorded."""
    return not a.get("sha256") or not b.get("sha256") or a["sha256"] == b["sha256"]


def drop_changed(current_rows: list[dict], runs: list[dict]) -> tuple[list[dict], dict]:
    """The stored runs without the rows that are not the current one's baseline: another artifact (sha256), or
    timed by another protocol (``timing_protocol``, 1 before it was recorded); {key: why}."""
    cur = {row_key(r): r for r in current_rows}
    changed, out = {}, []
    for run in runs:
        keep = []
        for r in run["rows"]:
            c = cur.get(row_key(r))
            if c is not None and not same_artifact(c, r):
                changed.setdefault(row_key(r), f"artifact changed (sha256 {r['sha256'][:12]} -> {c['sha256'][:12]})")
                continue
            if c is not None and r.get("timing_protocol", 1) != c.get("timing_protocol", 1):
                changed.setdefault(row_key(r), f"timing protocol changed ({r.get('timing_protocol', 1)} -> "
                                               f"{c.get('timing_protocol', 1)})")
                continue
            keep.append(r)
        out.append({**run, "rows": keep})
    return out, changed


def accuracy_findings(r: dict, base: dict | None, lim: dict, where: dict, resolution: float = 0.0) -> list[dict]:
    """The tracked metrics of an ok row worse than the newest baseline's by more than the slack; only
    against a baseline row scored on as many held-out samples (another sample count is another set:
    its MNE is not comparable). ``resolution``: the least worsening of the score fields that counts (the model's
    ``ModelSpec.accuracy_resolution`` for the row's precision: what two equally good builds differ by)."""
    out = []
    if base is None or (r.get("accuracy_n") is not None and base.get("accuracy_n") is not None
                        and r["accuracy_n"] != base["accuracy_n"]):
        return out
    for field, bound in TRACKED.items():
        cur, old, b = r.get(field), base.get(field), lim.get(bound)
        if cur is None or old is None or b is None:
            continue
        floor = resolution if field in SCORE_FIELDS else 0.0
        tolerated = max(ACCURACY_SLACK * b, floor)
        if cur - old > tolerated:
            why = (f"its resolution {floor:g} (> {ACCURACY_SLACK:g} x its bound {b:g})" if floor > ACCURACY_SLACK * b
                   else f"{ACCURACY_SLACK:g} x its bound {b:g}")
            out.append({"kind": f"accuracy:{field}", **where, "baseline": old, "current": cur,
                        "bound": tolerated, "verdict": "regression",
                        "detail": f"{field} {old:.4g} -> {cur:.4g}: worse by {cur - old:.4g} > {why}"})
    return out


def _rotated(r: dict | None, old: dict | None, backend: str) -> bool:
    """A row rotated out of either run (``harness.timing.rotating_rows``), or gone from this run on a backend that
    rotates (its other thread counts are no rows): no status change, the device was not asked tonight."""
    if (r or {}).get("rotated") or (old or {}).get("rotated"):
        return True
    if r is None:
        from harness.backends import BACKENDS
        from harness.timing.rotating_rows import every
        return every(BACKENDS.get(backend)) is not None
    return False


def status_findings(current_rows: list[dict], newest: dict) -> list[dict]:
    """ok in the newest baseline run -> anything else now (or missing): a regression; not ok -> ok: fixed;
    a known engine limit that runs again: reported. Rows of rotating backends compare only when measured."""
    out = []
    cur = {row_key(r): r for r in current_rows}
    for key in sorted(set(cur) | set(newest)):
        where = dict(zip(("model", "variant", "backend", "threads"), key))
        r, old = cur.get(key), newest.get(key)
        if (old or {}).get("rotated") and (r or {}).get("rotation_last"):   # the file's last run on the device
            old = {"status": r["rotation_last"].get("status"), "reason": "its last measurement on this backend"}
        if _rotated(r, old, where["backend"]):
            continue
        now = r.get("status") if r else "missing"
        was = old.get("status") if old else None
        if was == "ok" and now != "ok":
            out.append({"kind": "status", **where, "baseline": "ok", "current": now, "verdict": "regression",
                        "detail": (r or {}).get("reason") or "row missing from this run"})
        elif was not in (None, "ok") and now == "ok":
            out.append({"kind": "status", **where, "baseline": was, "current": "ok", "verdict": "fixed",
                        "detail": f"was {was}: {(old.get('reason') or '')[:120]}"})
        if r and r.get("known_limit_fixed"):
            out.append({"kind": "known-limit", **where, "baseline": "unsupported", "current": now,
                        "verdict": "fixed", "detail": f"known limit no longer reproduces: {r['known_limit_fixed']}"})
    return out
