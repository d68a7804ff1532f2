"""`blendbench compare`: pairing, verdicts and exit codes for stored runs and for artifact folders."""
from __future__ import annotations

import json
import shutil

import pytest

from harness.cli import main
from harness.compare import compare_sides, judge_pair, pair_rows
from harness.gate.bounds import load_thresholds


def row(variant, reps, model="blendshapes", fmt="tflite", prec="fp32", backend="litert", threads=1, mne=0.5,
        status="ok", reason=""):
    import statistics
    return {"model": model, "variant": variant, "format": fmt, "precision": prec, "backend": backend,
            "threads": threads, "status": status, "reason": reason, "p50_ms": statistics.median(reps),
            "p90_ms": max(reps), "repeat_p50_ms": list(reps), "mne_avg": mne, "mne_avg_noisy": mne + 0.3,
            "mne_lips": mne, "mne_eyes": mne, "bytes": 1000}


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
    slow = judge_pair(row("v", [1.0, 1.02, 0.98]), row("v", [1.5, 1.53, 1.47]), "same kind", True, th)
    assert slow["verdict"] == "worse" and slow["ratio"] == pytest.approx(1.5)
    fast = judge_pair(row("v", [1.0, 1.02, 0.98]), row("v", [0.5, 0.51, 0.49]), "same kind", True, th)
    assert fast["verdict"] == "better"
    acc = judge_pair(row("v", [1.0, 1.02, 0.98]), row("v", [1.0, 1.02, 0.98], mne=0.6), "same kind", True, th)
    assert acc["verdict"] == "worse" and acc["d_mne_avg"] == pytest.approx(0.1)
    broke = judge_pair(row("v", [1.0]), row("v", [1.0], status="failed", reason="crashed: signal SIGSEGV"),
                  "same kind", True, th)
    assert broke["verdict"] == "worse" and "SIGSEGV" in broke["reasons"][0]


def _run_dir(root, run_id, rows):
    d = root / run_id
    d.mkdir(parents=True)
    (d / "report.json").write_text(json.dumps({"schema": 1, "run_id": run_id, "rows": rows, "machine": {}}))
    return d


def test_two_stored_runs_exit_codes(tmp_path, capsys):
    a = _run_dir(tmp_path, "20260101T000000Z-aaaa", [row("x.tflite.fp32", [1.0, 1.01, 0.99])])
    same = _run_dir(tmp_path, "20260102T000000Z-bbbb", [row("x.tflite.fp32", [1.0, 1.02, 0.99])])
    slow = _run_dir(tmp_path, "20260103T000000Z-cccc", [row("x.tflite.fp32", [1.4, 1.42, 1.39])])
    assert main(["compare", str(a), str(same), "--reports", str(tmp_path)]) == 0
    assert "B is SAME" in capsys.readouterr().out
    assert main(["compare", "20260101T000000Z-aaaa", "20260103T000000Z-cccc", "--reports", str(tmp_path),
                 "--json", "--html", str(tmp_path / "c.html")]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["verdict"] == "worse" and doc["paired"] is False and doc["pairs"][0]["ratio"] > 1.3
    assert "worse" in (tmp_path / "c.html").read_text()
    assert main(["compare", str(a), str(tmp_path / "nope"), "--reports", str(tmp_path)]) == 2


def test_no_common_configuration_is_bad_input():
    from models.errors import BadInput
    side = lambda rows: {"source": "s", "kind": "run", "rows": rows}  # noqa: E731
    with pytest.raises(BadInput, match="no configuration"):
        compare_sides(side([row("a", [1.0])]), side([row("b", [1.0], backend="onnxruntime")]), load_thresholds())


def test_two_artifact_folders_bench_together(tmp_path, capsys):
    """B = A with a perturbed output (MNE is deterministic): worse, exit 1; rows paired per repeat."""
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
    assert rc == 1 and doc["paired"] and p["verdict"] == "worse" and p["d_mne_avg"] > 0 and p["repeats"] == 3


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
