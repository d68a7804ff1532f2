"""SQLite history (one transaction per run, crash safety, lock) and regression detection."""
from __future__ import annotations

import json
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

from harness.cli import main
from harness.history.store import History, HistoryLocked, nightly_lock
from harness.history.regression import compare, latency_test

REPO = Path(__file__).resolve().parents[1]


def make_run(run_id: str, level: float = 1.0, n_rep: int = 5, seed: int = 0, sd: float = 0.03,
             status: str = "ok") -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    for v, speed in (("blendshapes.onnx.fp32", 1.0), ("blendshapes.onnx.int8-dynamic", 0.6)):
        for t in (1, 2):
            reps = list(level * speed * np.exp(rng.normal(0, sd, n_rep)))
            rows.append({"model": "blendshapes", "variant": v, "format": "onnx", "precision": v.split(".")[-1],
                         "backend": "onnxruntime", "threads": t, "status": status, "reason": "",
                         "p50_ms": float(np.median(reps)), "p90_ms": float(np.max(reps)), "p99_ms": float(np.max(reps)),
                         "mne_avg": 4.0, "dmne": 0.001, "dmne_noisy": 0.002, "repeat_p50_ms": reps})
    return {"run_id": run_id, "created": f"2025-01-01T00:00:{run_id[-2:]}+00:00", "mode": "full", "rows": rows,
            "steps": [{"name": "bench", "status": "ok"}], "git_sha": "abc", "machine": {}, "versions": {}}


def test_store_and_read_back(tmp_path):
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        h.store_run(make_run("r01"))
        h.store_run(make_run("r02", seed=1))
        assert h.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert [r["run_id"] for r in h.runs()] == ["r02", "r01"]
        rows = h.run_rows("r01")
        assert len(rows) == 4 and len(rows[0]["repeat_p50_ms"]) == 5
        assert rows[0]["repeat_p50_ms"] == pytest.approx(make_run("r01")["rows"][0]["repeat_p50_ms"])
        assert h.db.execute("SELECT count(*) FROM repeats").fetchone()[0] == 40
        assert [b["run_id"] for b in h.recent(5, mode="full", exclude="r02")] == ["r01"]
        with pytest.raises(Exception, match="already stored"):
            h.store_run(make_run("r01"))
        assert h.db.execute("SELECT count(*) FROM rows").fetchone()[0] == 8


CRASH = """
import os, signal, sys
sys.path.insert(0, {repo!r}); sys.path.insert(0, {tests!r})
from test_history import make_run
from harness.history.store import History

class Bomb(dict):          # the 3rd row kills the process while its run's transaction is open
    def get(self, k, d=None):
        if k == "repeat_p50_ms":
            os.kill(os.getpid(), signal.SIGKILL)
        return super().get(k, d)

run = make_run("r99")
run["rows"][2] = Bomb(run["rows"][2])
History({db!r}).store_run(run)
"""


def test_killed_store_leaves_no_partial_rows(tmp_path):
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        h.store_run(make_run("r01"))
    code = CRASH.format(repo=str(REPO), tests=str(REPO / "tests"), db=str(db))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == -9, p.stderr
    with History(db) as h:
        assert h.integrity() == "ok"
        assert [r["run_id"] for r in h.runs()] == ["r01"]
        assert h.db.execute("SELECT count(*) FROM rows WHERE run_id='r99'").fetchone()[0] == 0
        assert h.db.execute("SELECT count(*) FROM rows").fetchone()[0] == 4
        assert h.db.execute("SELECT count(*) FROM repeats").fetchone()[0] == 20
        h.store_run(make_run("r99"))                       # the same run stores fine afterwards
        assert len(h.run_rows("r99")) == 4


HOLDER = """
import sys, time
sys.path.insert(0, {repo!r})
from harness.history.store import nightly_lock
with nightly_lock({db!r}):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_lock_refuses_a_second_writer(tmp_path, capsys):
    db = tmp_path / "h.sqlite"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER.format(repo=str(REPO), db=str(db))],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        t0 = time.monotonic()
        with pytest.raises(HistoryLocked, match=rf"another nightly holds the history lock \(pid {holder.pid}"):
            with nightly_lock(db, wait_s=0.5):
                pass
        assert 0.4 < time.monotonic() - t0 < 5
        # the CLI refuses the same way, before doing any work
        assert main(["nightly", "--db", str(db), "--lock-wait", "0.3", "--out", str(tmp_path / "a")]) == 2
        assert "refusing to interleave" in capsys.readouterr().err
        assert not (tmp_path / "a").exists()
    finally:
        holder.kill()
        holder.wait()
    with nightly_lock(db, wait_s=2):                       # released when the holder died
        pass


def _noisy_run(rng, level, n=20, within=0.03, between=0.01):
    shift = rng.normal(0, between)
    return list(level * np.exp(shift + rng.normal(0, within, n)))


def test_regression_detection_catches_15pct_and_not_aa_noise():
    rng = np.random.default_rng(42)
    trials, false_alarms, caught = 100, 0, 0
    for i in range(trials):
        base = [_noisy_run(rng, 1.0) for _ in range(5)]
        hist = base + [_noisy_run(rng, 1.0) for _ in range(5)]
        # alpha 0.0125: a nightly of 4 latency rows at the default family-wise 0.05
        false_alarms += latency_test(_noisy_run(rng, 1.0), base, hist, 0.0125, seed=i)["verdict"] == "regression"
        caught += latency_test(_noisy_run(rng, 1.15), base, hist, 0.0125, seed=i)["verdict"] == "regression"
    assert false_alarms / trials <= 0.05
    assert caught / trials >= 0.95


def test_run_to_run_noise_widens_the_margin():
    rng = np.random.default_rng(3)
    shifts = [0.0, 0.07, -0.07, 0.05, -0.05, 0.03, -0.03, 0.08, -0.08, 0.0]     # run levels spread ~6 %
    base = [_noisy_run(rng, float(np.exp(s)), between=0.0) for s in shifts]
    cur = _noisy_run(rng, 1.08, between=0.0)
    assert latency_test(cur, base[:1], [])["verdict"] == "regression"   # within-run noise alone: flagged
    t = latency_test(cur, base[:5], base)
    assert t["verdict"] == "ok" and t["run_sd_pct"] > 2                  # measured run-to-run noise: not


def test_a_quick_run_fails_only_on_slowdowns_past_its_floor():
    from harness.history.regression import QUICK_FLOOR_PCT
    base = [{"run_id": f"r0{i}", "rows": make_run(f"r0{i}", seed=i, n_rep=1)["rows"]} for i in range(3)]
    cur = make_run("r10", seed=10, n_rep=1)["rows"]
    cur[0]["repeat_p50_ms"] = [x * 1.15 for x in cur[0]["repeat_p50_ms"]]      # 15 %: past zero, under the floor
    cur[1]["repeat_p50_ms"] = [x * 1.6 for x in cur[1]["repeat_p50_ms"]]       # 60 %: past the floor
    full = compare(cur, base, common_mode=False)
    quick = compare(cur, base, common_mode=False, floor_pct=QUICK_FLOOR_PCT)
    verdicts = {r: {(f["variant"], f["threads"]): f["verdict"] for f in c["findings"]} for r, c in
                (("full", full), ("quick", quick))}
    assert verdicts["full"][("blendshapes.onnx.fp32", 1)] == verdicts["full"][("blendshapes.onnx.fp32", 2)] == "regression"
    assert verdicts["quick"][("blendshapes.onnx.fp32", 1)] == "slower (under the 20 % floor)"
    assert verdicts["quick"][("blendshapes.onnx.fp32", 2)] == "regression" and quick["regressions"] == 1


def test_compare_latency_accuracy_and_status():
    base = [{"run_id": f"r0{i}", "rows": make_run(f"r0{i}", seed=i)["rows"]} for i in range(3)]
    cur = make_run("r10", seed=10)["rows"]
    cur[0]["repeat_p50_ms"] = [x * 1.3 for x in cur[0]["repeat_p50_ms"]]       # fp32 1t: 30 % slower
    cur[2]["dmne"] = cur[2]["dmne"] + 0.1                                      # int8 1t: 0.1 worse > 0.2 x 0.3
    cur[3].update(status="failed", reason="worker crashed: signal 11")          # int8 2t: was ok
    thresholds = {"fp32": {"dmne_clean": 0.01, "dmne_noisy": 0.01},
                  "int8-dynamic": {"dmne_clean": 0.3, "dmne_noisy": 0.3}}
    c = compare(cur, base, thresholds)
    regs = {(f["kind"], f["variant"], f["threads"]) for f in c["findings"] if f["verdict"] == "regression"}
    assert regs == {("latency", "blendshapes.onnx.fp32", 1), ("accuracy:dmne", "blendshapes.onnx.int8-dynamic", 1),
                    ("status", "blendshapes.onnx.int8-dynamic", 2)}
    assert c["regressions"] == 3 and c["summary"].startswith("3 regression(s)")
    gone = [r for r in make_run("r12", seed=12)["rows"] if r["threads"] == 1]          # the 2-thread rows missing
    missing = {(f["variant"], f["current"]) for f in compare(gone, base, thresholds)["findings"] if f["kind"] == "status"}
    assert missing == {("blendshapes.onnx.fp32", "missing"), ("blendshapes.onnx.int8-dynamic", "missing")}
    new = make_run("r13", seed=13)["rows"]
    for r in base[0]["rows"] + base[1]["rows"] + base[2]["rows"]:
        r["sha256"] = "a" * 64
    for r in new:
        r["sha256"] = "a" * 64 if r["variant"].endswith("int8-dynamic") else "b" * 64
    new[0]["repeat_p50_ms"] = [x * 1.3 for x in new[0]["repeat_p50_ms"]]              # new file: not a regression
    c = compare(new, base, thresholds)
    fresh = [f for f in c["findings"] if f["verdict"] == "new baseline"]
    assert {f["variant"] for f in fresh} == {"blendshapes.onnx.fp32"} and "sha256 aaaaaaaaaaaa -> bbbbbbbbbbbb" \
        in fresh[0]["detail"] and c["regressions"] == 0 and "start a new baseline" in c["summary"]
    assert compare(make_run("r11", seed=11)["rows"], base, thresholds)["regressions"] == 0
    assert compare(cur, [], thresholds)["summary"] == "no baseline yet (first stored run)"
    other_set = make_run("r14", seed=14)["rows"]                 # scored on another number of samples
    for r in base[0]["rows"]:
        r["accuracy_n"] = 64
    other_set[2].update(dmne=other_set[2]["dmne"] + 0.1, accuracy_n=32)
    assert not [f for f in compare(other_set, base, thresholds)["findings"] if f["kind"].startswith("accuracy")]


def test_history_command(tmp_path, capsys):
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        for i in range(3):
            h.store_run(make_run(f"r0{i}", level=1 + 0.1 * i, seed=i))
    png = tmp_path / "trend.png"
    assert main(["history", "--db", str(db), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "r02" in out and "blendshapes.onnx.int8-dynamic" in out and "+" in out
    assert png.read_bytes().startswith(b"\x89PNG")
    assert main(["history", "--db", str(db), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert len(data["runs"]) == 3 and len(data["trends"]) == 4 and len(data["trends"][0]["p50_ms"]) == 3
    assert main(["history", "--db", str(tmp_path / "missing.sqlite")]) == 2


def test_nightly_records_failures_and_still_writes_the_report(tmp_path, monkeypatch, capsys):
    """Orchestration with stand-in steps: export ok, validate raises, bench rows; then a slow run regresses."""
    level = {"x": 1.0}
    counter = iter(range(100))
    fake = {name: types.ModuleType(name) for name in ("quantization.export", "harness.gate.validate", "harness.timing.bench")}
    fake["quantization.export"].export_all = lambda out, models, **kw: {"schema": 1, "variants": []}
    fake["harness.gate.validate"].validate_dir = lambda d, **kw: (_ for _ in ()).throw(RuntimeError("validator exploded"))
    fake["harness.gate.validate"].load_thresholds = lambda path=None: {"fp32": {"dmne_clean": 0.01, "dmne_noisy": 0.01}}
    def one_row_slower(seed):       # row 0 at level["x"], the other rows unchanged
        rows = make_run("x", seed=seed)["rows"]
        rows[0]["repeat_p50_ms"] = [x * level["x"] for x in rows[0]["repeat_p50_ms"]]
        return rows
    fake["harness.timing.bench"].run_bench = lambda d, **kw: {
        "rows": one_row_slower(next(counter)), "machine": {"cpu": "test"}, "versions": {}}
    for name, mod in fake.items():
        monkeypatch.setitem(sys.modules, name, mod)
    args = ["nightly", "--db", str(tmp_path / "h.sqlite"), "--reports", str(tmp_path / "reports"),
            "--out", str(tmp_path / "art"), "--threads", "1", "--no-baselines"]
    assert main(args) == 3                                  # validate failed: a gate failure
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "FAIL" in line and "failed steps: validate" in line
    rep = json.loads((tmp_path / "reports" / "latest" / "report.json").read_text())
    steps = {s["name"]: s for s in rep["steps"]}
    assert steps["validate"]["status"] == "failed" and "validator exploded" in steps["validate"]["error"]
    assert steps["store"]["status"] == "ok" and steps["compare"]["status"] == "ok"
    assert rep["comparison"]["summary"] == "no baseline yet (first stored run)"
    assert "validator exploded" in (tmp_path / "reports" / "latest" / "report.html").read_text()

    fake["harness.gate.validate"].validate_dir = lambda d, **kw: {"passed": True, "variants": []}
    assert main(args) == 0
    level["x"] = 1.3
    assert main(args) == 1
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "regression(s)" in line and "latency +" in line
    with History(tmp_path / "h.sqlite") as h:
        runs = h.runs()
        assert len(runs) == 3 and runs[0]["regressions"] >= 1 and h.integrity() == "ok"


def test_no_latency_verdict_without_any_noise_estimate():
    assert latency_test([1.5], [[1.0]], [])["verdict"] == "insufficient data"
    assert latency_test([1.5], [[1.0], [1.01], [0.99]])["verdict"] == "regression"   # 3 runs: noise known


def test_common_mode_factor_divides_out_a_whole_run_shift_not_one_row():
    from harness.history.regression import common_mode_factors, normalize_runs
    rng = np.random.default_rng(5)
    levels = {f"row{i}": float(np.exp(rng.normal(0, 1))) for i in range(8)}

    def run(shift, slow_row=None):
        return {k: list(v * shift * (1.15 if k == slow_row else 1.0) * np.exp(rng.normal(0, 0.005, 5)))
                for k, v in levels.items()}
    runs = [run(1.0), run(1.1), run(0.95), run(1.05, slow_row="row3")]
    f = common_mode_factors(runs)
    assert f[1] / f[0] == pytest.approx(1.1, rel=0.02) and f[2] / f[0] == pytest.approx(0.95, rel=0.02)
    normed, _ = normalize_runs(runs)
    assert np.median(normed[3]["row3"]) / np.median(normed[0]["row3"]) == pytest.approx(1.15, rel=0.03)
    assert np.median(normed[1]["row0"]) / np.median(normed[0]["row0"]) == pytest.approx(1.0, abs=0.02)
    assert common_mode_factors([{"a": [1.0]}, {"a": [2.0]}]) == [1.0, 1.0]      # too few rows: no factor


def test_a_whole_run_shift_is_reported_not_failed():
    base = [{"run_id": f"r0{i}", "rows": make_run(f"r0{i}", seed=i)["rows"]} for i in range(3)]
    cur = make_run("r10", seed=10)["rows"]
    for r in cur:
        r["repeat_p50_ms"] = [x * 1.3 for x in r["repeat_p50_ms"]]             # every row 30 % slower
    c = compare(cur, base, {})
    assert c["common_mode"]["applied"] and c["common_mode"]["current_pct"] > 10 and c["regressions"] == 0
    shift = next(f for f in c["findings"] if f["kind"] == "latency:common-mode")
    assert shift["verdict"] == "shift: slower" and "every row moved together (shift: slower" in c["summary"]
    raw = compare(cur, base, {}, common_mode=False)
    assert raw["common_mode"]["current_pct"] == 0.0 and raw["regressions"] == 4


def test_rows_timed_by_another_protocol_start_a_new_baseline():
    base = [{"run_id": f"r0{i}", "rows": make_run(f"r0{i}", seed=i)["rows"]} for i in range(3)]
    cur = make_run("r10", seed=10)["rows"]
    for r in cur:
        r["timing_protocol"] = 2                    # the stored rows have none: protocol 1
        r["repeat_p50_ms"] = [x * 1.3 for x in r["repeat_p50_ms"]]
    c = compare(cur, base, {})
    fresh = [f for f in c["findings"] if f["verdict"] == "new baseline"]
    assert len(fresh) == 4 and "timing protocol changed (1 -> 2): a new baseline starts" in fresh[0]["detail"]
    assert c["regressions"] == 0


def test_the_latency_test_compares_p10_once_every_run_has_it():
    from harness.history.regression import repeat_stat
    base = [{"run_id": f"r0{i}", "rows": make_run(f"r0{i}", seed=i)["rows"]} for i in range(3)]
    cur = make_run("r10", seed=10)["rows"]
    for run in [cur, *[b["rows"] for b in base]]:
        for r in run:
            r["repeat_p10_ms"] = [x * 0.9 for x in r["repeat_p50_ms"]]
    assert repeat_stat([cur, *[b["rows"] for b in base]]) == "p10"
    cur[0]["repeat_p10_ms"] = [x * 1.3 for x in cur[0]["repeat_p10_ms"]]      # p10 30 % slower, p50 as before
    c = compare(cur, base, {})
    assert c["statistic"] == "p10 per repeat" and c["regressions"] == 1
    del base[0]["rows"][0]["repeat_p10_ms"]                                    # one stored row without: p50 for all
    assert compare(cur, base, {})["statistic"] == "p50 per repeat"


def test_class_pooled_test_holds_alpha_and_catches_a_10pct_slowdown_of_one_row(monkeypatch):
    import harness.history.regression as regression
    monkeypatch.setattr(regression, "POOLED_T", True)                          # measured, not the default
    # 24 rows of one runtime x threads, 3 repeats, within-run 2 %, run-to-run 0.5 % per row, 1 % per runtime
    rng = np.random.default_rng(7)
    levels = np.exp(rng.normal(0, 1, 24))

    def run(run_id, slow=None):
        shift = rng.normal(0, 0.01)
        rows = []
        for i, lv in enumerate(levels):
            reps = lv * np.exp(shift + rng.normal(0, 0.005) + rng.normal(0, 0.02, 3)) * (1.10 if i == slow else 1)
            rows.append({"model": "m", "variant": f"m.v{i}", "format": "onnx", "precision": "fp32",
                         "backend": "onnxruntime", "threads": 1, "status": "ok", "p50_ms": float(np.median(reps)),
                         "repeat_p50_ms": list(reps), "repeat_p10_ms": list(reps * 0.95)})
        return {"run_id": run_id, "rows": rows}
    false_alarms = caught = 0
    trials = 40
    for t in range(trials):
        base = [run(f"b{t}-{i}") for i in range(5)]
        aa = compare(run(f"c{t}")["rows"], base, {})
        false_alarms += aa["regressions"] > 0
        slow = compare(run(f"s{t}", slow=t % 24)["rows"], base, {})
        caught += any(f["verdict"] == "regression" and f["variant"] == f"m.v{t % 24}" for f in slow["findings"])
        assert all(f["stats"]["dof"] for f in aa["findings"] if f["kind"] == "latency")     # the t test decided
    assert false_alarms / trials <= 0.1 and caught / trials >= 0.9


def test_fewer_than_3_stored_runs_take_a_prior_run_to_run_noise():
    base = [{"run_id": f"r0{i}", "rows": make_run(f"r0{i}", seed=i, sd=0.005)["rows"]} for i in range(2)]
    cur = make_run("r10", seed=10, sd=0.005)["rows"]
    cur[0]["repeat_p50_ms"] = [x * 1.04 for x in cur[0]["repeat_p50_ms"]]       # fp32 1t: 4 % slower
    cur[2]["repeat_p50_ms"] = [x * 1.3 for x in cur[2]["repeat_p50_ms"]]        # int8 1t: 30 % slower
    c = compare(cur, base, {})
    regs = {(f["variant"], f["threads"]) for f in c["findings"] if f["verdict"] == "regression"}
    assert regs == {("blendshapes.onnx.int8-dynamic", 1)} and "provisional" in c["summary"]
    f = next(f for f in c["findings"] if f["variant"] == "blendshapes.onnx.fp32" and f["threads"] == 1)
    assert f["verdict"] == "ok" and "unknown (taken as 3%)" in f["detail"]


def test_runs_of_another_cpu_are_left_out_of_the_baseline(tmp_path):
    """"this-machine" can be a new machine each night: a baseline measured on another CPU is not this one's."""
    from harness.machine import machine_line, same_machine
    from harness.cluster.per_device import compare_step
    epyc = {"cpu": "AMD EPYC", "isa": "avx2 fma f16c", "cores_logical": 2}
    xeon = {"cpu": "Intel Xeon", "isa": "avx2 fma f16c avx512f avx512_vnni", "cores_logical": 2}
    assert same_machine(epyc, {**epyc, "mem_gb": 4}) and same_machine(epyc, {"cpu": "AMD EPYC"})   # older records
    assert not same_machine(epyc, xeon) and not same_machine(epyc, {**epyc, "isa": "avx2"})
    assert machine_line(epyc) == "AMD EPYC (avx2 fma f16c), 2 cores"
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        for k, m in enumerate((xeon, xeon, epyc)):
            h.store_run({**make_run(f"r0{k}", seed=k), "machine": m})
    cur = make_run("r09", seed=9)["rows"]
    for r in cur:
        r["device"] = "this-machine"
    args = types.SimpleNamespace(db=db, baseline_runs=5, config=None, alpha=0.01)
    c = compare_step(args, "r09", "full", cur, ["this-machine"], stored=False, machine=epyc)
    assert c["baseline_runs"] == ["r02"] and c["other_machine_runs"] == ["r01", "r00"]
    assert "2 stored run(s) of another machine left out, e.g. Intel Xeon" in c["summary"]
    c = compare_step(args, "r09", "full", cur, ["this-machine"], stored=False)
    assert c["baseline_runs"] == ["r02", "r01", "r00"] and "left out" not in c["summary"]


def test_detector_int8_score_changes_under_its_resolution_are_not_regressions():
    """The detector's int8 AP moves ~1.2 points between equally good builds (ModelSpec.accuracy_resolution):
    a 7-bit calibration rebuild (noisy -0.90) is no finding; a 1.5-point loss is, and fp16 keeps 0.2 x its bound."""
    from harness.history.regression import _resolution
    from harness.history.findings import accuracy_findings
    assert _resolution("detector", "int8-static") == 1.2 and _resolution("detector", "fp16") == 0.0
    assert _resolution("not-a-model", "int8-static") == 0.0
    lim = {"dmne_clean": 2.0, "dmne_noisy": 2.0}
    base = {"mne_avg_noisy": 14.0, "dmne_noisy": 0.0}
    where = {"model": "detector", "variant": "detector.onnx.int8-static", "backend": "onnxruntime", "threads": 1}
    assert accuracy_findings({"mne_avg_noisy": 14.9, "dmne_noisy": 0.9}, base, lim, where, 1.2) == []
    got = accuracy_findings({"mne_avg_noisy": 15.5, "dmne_noisy": 1.5}, base, lim, where, 1.2)
    assert {f["kind"] for f in got} == {"accuracy:mne_avg_noisy", "accuracy:dmne_noisy"}
    assert all("resolution 1.2" in f["detail"] for f in got)
    assert len(accuracy_findings({"mne_avg_noisy": 14.9, "dmne_noisy": 0.9}, base, lim, where)) == 2
