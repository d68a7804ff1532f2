"""`blendbench compare`: pairing, verdicts and exit codes for stored runs and for artifact folders."""
from __future__ import annotations

import json
import shutil

import pytest

from harness.cli import main
from harness.compare import compare_sides, judge_pair, pair_rows
from harness.gate.bounds import load_thresholds


def row(variant, reps, model="blendshapes", fmt="tflite", prec="fp32", backend="litert", threads=1, mne=0.5,
        status="ok", reason="", p10=None, samples=None):
    """A synthetic bench row: per-repeat p50s ``reps`` (and p10s ``p10``); ``samples``: per-sample MNE of the clean
    set (the row's mne_avg is their mean)."""
    import statistics
    r = {"model": model, "variant": variant, "format": fmt, "precision": prec, "backend": backend,
         "threads": threads, "status": status, "reason": reason, "p50_ms": statistics.median(reps),
         "p90_ms": max(reps), "repeat_p50_ms": list(reps), "mne_avg": mne, "mne_avg_noisy": mne + 0.3,
         "mne_lips": mne, "mne_eyes": mne, "bytes": 1000}
    if p10 is not None:
        r["repeat_p10_ms"] = list(p10)
    if samples is not None:
        r.update(mne_avg=float(sum(samples) / len(samples)), accuracy_n=len(samples),
                 sample_errors={"mne_avg": [float(x) for x in samples]})
    return r


def test_pairs_by_kind_then_by_format():
    a = [row("ours.tflite.fp32", [1.0]), row("ours.tflite.fp16", [1.0], prec="fp16"),
         row("ours.torch", [5.0], fmt="torch", backend="torch")]
    b = [row("mp.tflite.fp16", [2.0], prec="fp16")]
    pairs = pair_rows(a, b)
    assert [(x["variant"], y["variant"], how) for x, y, how in pairs] == [
        ("ours.tflite.fp16", "mp.tflite.fp16", "same kind")]
    pairs = pair_rows(a[:1], b)
    assert pairs[0][2] == "same format"


def test_verdicts():
    th = load_thresholds()
    same = judge_pair(row("v", [1.0, 1.02, 0.98]), row("v", [1.0, 1.03, 0.99]), "same kind", True, th)
    assert same["verdict"] == "same" and same["ratio_lo"] < 1 < same["ratio_hi"]
    assert same["interval"] == [same["ratio_lo"], same["ratio_hi"]] and same["repeats"] == 3
    slow = judge_pair(row("v", [1.0, 1.02, 0.98]), row("v", [1.5, 1.53, 1.47]), "same kind", True, th)
    assert slow["verdict"] == "worse" and slow["ratio"] == pytest.approx(1.5)
    fast = judge_pair(row("v", [1.0, 1.02, 0.98]), row("v", [0.5, 0.51, 0.49]), "same kind", True, th)
    assert fast["verdict"] == "better"
    # an interval across the edge of the ±5 % band is neither same nor worse
    unsure = judge_pair(row("v", [1.0, 1.0, 1.0]), row("v", [1.02, 1.06, 1.10]), "same kind", True, th)
    assert unsure["verdict"] == "unknown" and unsure["ratio_lo"] < 1.05 < unsure["ratio_hi"]
    broke = judge_pair(row("v", [1.0]), row("v", [1.0], status="failed", reason="crashed: signal SIGSEGV"),
                  "same kind", True, th)
    assert broke["verdict"] == "worse" and "SIGSEGV" in broke["reasons"][0]


def test_one_repeat_is_not_compared(tmp_path, capsys):
    th = load_thresholds()
    for paired in (True, False):
        p = judge_pair(row("v", [1.0]), row("v", [1.5]), "same kind", paired, th)
        assert p["verdict"] == "not compared: one repeat" and p["latency_verdict"] == "not compared: one repeat"
        assert p["ratio"] == pytest.approx(1.5) and p["ratio_lo"] is None and p["interval"] is None
    a = _run_dir(tmp_path, "20260101T000000Z-aaaa", [row("x.tflite.fp32", [1.0])])
    b = _run_dir(tmp_path, "20260102T000000Z-bbbb", [row("x.tflite.fp32", [2.0])])
    assert main(["compare", str(a), str(b), "--reports", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| not compared: one repeat |" in out and "B is NOT COMPARED" in out


def test_stored_run_interval_adds_the_run_to_run_noise():
    from harness.history.statistic import PRIOR_RUN_SD_PCT, prior_run_sd, stored_run_sd
    from harness.imports.ratios import ratio_ci
    th = load_thresholds()
    ra, rb = [1.0, 1.02, 0.98], [1.05, 1.08, 1.02]
    within = ratio_ci(rb, ra, paired=False)
    # no history: each run's level is assumed to wander by the prior
    p = judge_pair(row("v", ra), row("v", rb), "same kind", False, th)
    assert p["se_log"] ** 2 == pytest.approx(within["se"] ** 2 + 2 * prior_run_sd() ** 2)
    assert p["ratio_lo"] < within["lo"] and p["ratio_hi"] > within["hi"] and p["run_noise"] == "assumed"
    assert f"run-to-run noise assumed ({PRIOR_RUN_SD_PCT:g} % per run)" in p["notes"]
    # a history of six nights measures it: the same noise model as the regression check
    levels = [1.0, 1.04, 0.97, 1.02, 0.95, 1.03]
    hist = [{"run_id": f"r{i}", "rows": [row("v", [x * f for f in (1.0, 1.01, 0.99)])]} for i, x in enumerate(levels)]
    side = lambda reps, kind="run": {"source": "s", "kind": kind, "rows": [row("v", reps)]}  # noqa: E731
    doc = compare_sides(side(ra), side(rb), th, history=hist)
    (q,) = doc["pairs"]
    (sd, runs), = stored_run_sd([row("v", ra)], hist, "p50").values()
    assert runs == 6 and sd > 0 and q["run_noise"] == "history" and not any("assumed" in n for n in q["notes"])
    assert q["se_log"] ** 2 == pytest.approx(within["se"] ** 2 + 2 * sd ** 2)
    # two artifact folders benched in one run keep the paired interval (no run-to-run term)
    paired = compare_sides(side(ra, "artifacts"), side(rb, "artifacts"), th, history=hist)["pairs"][0]
    assert paired["ratio_lo"] == pytest.approx(ratio_ci(rb, ra, paired=True)["lo"]) and "run_noise" not in paired


def test_accuracy_difference_gets_an_interval_over_samples():
    import numpy as np
    th = load_thresholds()
    rng = np.random.default_rng(1)
    base = 0.5 + 0.1 * rng.standard_normal(64)
    reps = [1.0, 1.02, 0.98]
    a = row("v", reps, samples=base)
    worse = judge_pair(a, row("v", reps, samples=base + 0.1 + 0.02 * rng.standard_normal(64)), "same kind", True, th)
    (e, noisy) = worse["accuracy"]
    assert e["metric"] == "mne_avg" and e["samples"] == 64 and e["lo"] < e["delta"] < e["hi"]
    assert e["delta"] == pytest.approx(worse["d_mne_avg"]) and e["lo"] > e["bound"] and e["verdict"] == "worse"
    assert worse["verdict"] == "worse" and noisy["note"] == "no interval: aggregate metrics only"
    same = judge_pair(a, row("v", reps, samples=base + 0.001 * rng.standard_normal(64)), "same kind", True, th)
    assert same["accuracy"][0]["verdict"] == "same" and same["verdict"] == "same"
    # aggregate metrics only: a delta, no interval, no accuracy verdict beyond each side's own bounds
    bare = judge_pair(row("v", reps), row("v", reps, mne=0.6), "same kind", True, th)
    assert bare["d_mne_avg"] == pytest.approx(0.1) and bare["accuracy"][0]["verdict"] is None
    assert bare["accuracy"][0]["note"] == "no interval: aggregate metrics only" and bare["verdict"] == "same"
    assert (bare["accuracy_a"], bare["accuracy_b"]) == ("within bound", "within bound")
    over = row("v", reps, mne=0.6, status="failed", reason="accuracy (dmne 0.1 > 0.01)")
    over["failures"] = [{"metric": "dmne", "value": 0.1, "bound": 0.01, "op": "<="}]
    judged = judge_pair(row("v", reps), over, "same kind", True, th)
    assert judged["verdict"] == "worse" and judged["accuracy_b"] == "over bound"


def test_statistic_is_the_regression_checks():
    from harness.history import regression
    th = load_thresholds()
    a = [row("v", [2.0, 2.02, 1.98], p10=[1.0, 1.01, 0.99])]
    b = [row("v", [2.0, 2.02, 1.98], p10=[1.5, 1.52, 1.48])]       # the fastest tenth slowed, the median not
    side = lambda rows: {"source": "s", "kind": "run", "rows": rows}  # noqa: E731
    doc = compare_sides(side(a), side(b), th)
    assert doc["statistic"] == regression.compare(b, [{"run_id": "a", "rows": a}])["statistic"] == "p10 per repeat"
    assert doc["pairs"][0]["statistic"] == "p10" and doc["pairs"][0]["ratio"] == pytest.approx(1.5)
    assert doc["pairs"][0]["verdict"] == "worse"
    del b[0]["repeat_p10_ms"]             # one row without the p10: both compare each repeat's p50
    doc = compare_sides(side(a), side(b), th)
    assert doc["statistic"] == regression.compare(b, [{"run_id": "a", "rows": a}])["statistic"] == "p50 per repeat"
    assert doc["pairs"][0]["ratio"] == pytest.approx(1.0)


def _run_dir(root, run_id, rows):
    d = root / run_id
    d.mkdir(parents=True)
    (d / "report.json").write_text(json.dumps({"schema": 1, "run_id": run_id, "rows": rows, "machine": {}}))
    return d


def test_two_stored_runs_exit_codes(tmp_path, capsys):
    a = _run_dir(tmp_path, "20260101T000000Z-aaaa", [row("x.tflite.fp32", [1.0, 1.01, 0.99])])
    same = _run_dir(tmp_path, "20260102T000000Z-bbbb", [row("x.tflite.fp32", [1.0, 1.02, 0.99])])
    slow = _run_dir(tmp_path, "20260103T000000Z-cccc", [row("x.tflite.fp32", [1.4, 1.42, 1.39])])
    # two nights: each run's level wanders by the assumed 3 %, so ±5 % cannot be told apart from no change
    assert main(["compare", str(a), str(same), "--reports", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "B is UNKNOWN" in out and "run-to-run noise assumed" in out and "| p50 |" in out
    assert main(["compare", str(a), str(same), "--reports", str(tmp_path), "--tolerance", "10"]) == 0
    assert "B is SAME" in capsys.readouterr().out
    assert main(["compare", "20260101T000000Z-aaaa", "20260103T000000Z-cccc", "--reports", str(tmp_path),
                 "--json", "--html", str(tmp_path / "c.html")]) == 1
    doc = json.loads(capsys.readouterr().out)
    (p,) = doc["pairs"]
    assert doc["verdict"] == "worse" and doc["paired"] is False and p["ratio"] > 1.3
    assert p["interval"][0] > 1.05 and p["repeats"] == 3 and p["statistic"] == "p50"
    assert "worse" in (tmp_path / "c.html").read_text()
    assert main(["compare", str(a), str(tmp_path / "nope"), "--reports", str(tmp_path)]) == 2


def test_stored_runs_take_the_run_to_run_noise_from_the_history(tmp_path, capsys):
    from harness.history.store import History
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        for i, x in enumerate([1.0, 1.01, 0.99, 1.005, 0.995, 1.0]):
            h.store_run({"run_id": f"2026010{i + 1}T000000Z-run{i}", "created": f"2026-01-0{i + 1}T00:00:00Z",
                         "mode": "nightly", "rows": [row("x.tflite.fp32", [x * f for f in (1.0, 1.01, 0.99)])]})
    assert main(["compare", "20260101T000000Z-run0", "20260106T000000Z-run5", "--db", str(db),
                 "--reports", str(tmp_path / "none"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    (p,) = doc["pairs"]
    assert p["run_noise"] == "history" and p["noise_runs"] == {"a": 5, "b": 5} and p["run_sd_pct"]["a"] < 3
    assert "last 5 stored runs" in doc["method"]


def test_no_common_configuration_is_bad_input():
    from models.errors import BadInput
    side = lambda rows: {"source": "s", "kind": "run", "rows": rows}  # noqa: E731
    with pytest.raises(BadInput, match="no configuration"):
        compare_sides(side([row("a", [1.0])]), side([row("b", [1.0], backend="onnxruntime")]), load_thresholds())


def test_two_artifact_folders_bench_together(tmp_path, capsys):
    """B = A with a perturbed output: rows paired per pass, the MNE delta shown without an interval."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    from harness.imports.importer import import_file
    from quantization.export import export_all
    a = tmp_path / "A"
    export_all(a, ["blendshapes-tiny"], calib_n=8, progress=False, variants="onnx.fp32")
    b = tmp_path / "B"
    shutil.copytree(a, b)
    m = onnx.load(a / "blendshapes-tiny/onnx_fp32.onnx")
    for node in m.graph.node:
        node.output[:] = ["raw" if o == "blendshapes" else o for o in node.output]
    m.graph.initializer.append(numpy_helper.from_array(np.full((1,), 0.2, np.float32), "off"))
    m.graph.node.append(helper.make_node("Add", ["raw", "off"], ["blendshapes"]))
    onnx.save(m, tmp_path / "p.onnx")
    import_file(tmp_path / "p.onnx", "blendshapes-tiny", "blendshapes-tiny.onnx.fp32", b, release="candidate")
    rc = main(["compare", str(a), str(b), "--backends", "onnxruntime", "--threads", "1", "--quick", "--n", "8",
               "--json"])
    doc = json.loads(capsys.readouterr().out)
    (p,) = doc["pairs"]
    assert doc["paired"] and p["repeats"] == 3 and p["statistic"] == "p10" and "run_noise" not in p
    assert p["ratio_lo"] < p["ratio"] < p["ratio_hi"]          # its verdict is the timing's: not asserted
    # bench rows store aggregate metrics only: the worse MNE is shown, with no interval and no verdict of its own
    (clean, _noisy) = p["accuracy"]
    assert p["d_mne_avg"] > 0 and clean["verdict"] is None and clean["note"] == "no interval: aggregate metrics only"
    assert rc == (1 if doc["verdict"] == "worse" else 0)


def test_bench_store_makes_a_run_report_and_history_see(tmp_path, capsys):
    from harness.history.store import History
    from quantization.export import export_all
    art = tmp_path / "art"
    export_all(art, ["blendshapes-tiny"], calib_n=8, progress=False, variants="onnx.fp32")
    db, reps = tmp_path / "h.sqlite", tmp_path / "reports"
    rc = main(["bench", str(art), "--backends", "onnxruntime", "--threads", "1", "--quick", "--n", "8",
               "--no-accuracy", "--store", "--reports", str(reps), "--db", str(db)])
    out = capsys.readouterr().out
    assert rc == 0 and "stored as run" in out
    with History(db, create=False) as h:
        (run,) = h.runs()
    assert run["mode"] == "adhoc" and (reps / run["run_id"] / "report.html").is_file()
    assert main(["report", run["run_id"], "--reports", str(reps)]) == 0
    assert main(["history", "--db", str(db), "--json"]) == 0
    assert main(["compare", run["run_id"], run["run_id"], "--reports", str(reps), "--db", str(db)]) == 0
