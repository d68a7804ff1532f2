"""Every thread count checks its own outputs, the cheap way when they are the first thread count's.

A row at another thread count runs 32 samples per set drawn with the night's seed: bit-identical to the
1-thread row's outputs on them, that row's metrics stand (said in the row); different numbers, the row runs
the whole sets and is scored on them, so a bug that only shows with 2 threads fails its row.
"""
from __future__ import annotations

from harness.timing.bench import run_bench


def test_a_two_thread_only_bug_fails_its_row_and_clean_rows_say_how_they_were_checked(tiny_artifacts):
    res = run_bench(tiny_artifacts, backends=["onnxruntime", "doubles:ThreadSkewedBackend"], threads=(1, 2),
                    quick=True, timeout=30, n_eval=64, progress=False, protocol={"min_runs": 10, "min_s": 0.02},
                    check_seed=3)
    rows = {(r["backend"], r["threads"]): r for r in res["rows"] if r["format"] == "onnx"}
    assert rows[("onnxruntime", 1)]["status"] == "ok" and not rows[("onnxruntime", 1)].get("accuracy_note")
    clean = rows[("onnxruntime", 2)]
    assert clean["status"] == "ok" and "32 samples per set drawn with seed 3 bit-identical" in clean["accuracy_note"]
    assert clean["accuracy_check"] == "subset" and clean["check_seed"] == 3
    assert clean["max_abs"] == rows[("onnxruntime", 1)]["max_abs"]
    assert rows[("test-thread-skewed", 1)]["status"] == "ok"
    bad = rows[("test-thread-skewed", 2)]
    assert bad["status"] == "failed" and bad["reason"].startswith("accuracy (max_abs"), bad["reason"]
    assert bad["accuracy_n"] == 64 and not bad.get("accuracy_note") and bad["accuracy_check"] == "full"


def test_bench_rows_take_the_outputs_validate_measured_for_the_same_configuration(tiny_artifacts):
    from harness.gate.validate import validate_dir
    val = validate_dir(tiny_artifacts, n=64, backends=["onnxruntime"])
    assert val["passed"]
    res = run_bench(tiny_artifacts, backends=["onnxruntime"], threads=(1, 2), quick=True, timeout=30, n_eval=64,
                    progress=False, protocol={"min_runs": 10, "min_s": 0.02})
    rows = {r["threads"]: r for r in res["rows"] if r["backend"] == "onnxruntime"}
    assert rows[1]["status"] == "ok" and rows[1]["accuracy_note"].startswith("outputs from validate's worker")
    check = next(v for v in val["variants"] if v["runtime"] == "onnxruntime")
    assert rows[1]["max_abs"] == check["max_abs"]
    assert "bit-identical" in rows[2]["accuracy_note"]
