"""Backend faults become their own rows with status and reason; the run goes on.

One bench run over the tiny model's ONNX fp32 file with every fault at once:
segfault, hang past the timeout, out of memory under the worker's memory cap,
NaN outputs, all-zero outputs, right shape with wrong numbers, an engine that
says "unsupported", and a missing backend; the healthy onnxruntime row is ok
and the report counts the failures.
"""
from __future__ import annotations

import pytest

from harness.timing.bench import run_bench
from harness.report.write import failure_summary

FAULTS = {  # backend -> (status, text the reason must hold)
    "doubles:CrashingBackend": ("failed", "crashed: signal SIGSEGV"),
    "doubles:HangingBackend": ("failed", "timeout after 8s"),
    "doubles:OOMBackend": ("failed", "out of memory (limit 1024 MB)"),
    "doubles:NaNBackend": ("failed", "accuracy (max_abs nan > "),
    "doubles:ZerosBackend": ("failed", "accuracy (max_abs "),
    "doubles:SkewedBackend": ("failed", "accuracy (max_abs "),
    "doubles:UnsupportedBackend": ("failed", "unsupported: test engine has no kernel"),
    "doubles:MissingBackend": ("skipped", "skipped: test-missing is not installed on purpose"),
}


@pytest.fixture(scope="module")
def bench(tiny_artifacts, monkeypatch_module):
    monkeypatch_module.setattr("harness.workers.runner.DEFAULT_MEM_LIMIT_MB", 1024)
    return run_bench(tiny_artifacts, backends=["onnxruntime", "litert", *FAULTS], threads=(1,), quick=True,
                     timeout=8, n_eval=8, progress=False, protocol={"min_runs": 10, "min_s": 0.02})


def test_every_fault_is_its_own_row_and_the_run_goes_on(bench):
    from harness.backends import resolve_backend
    rows = {(r["format"], r["backend"]): r for r in bench["rows"]}
    for ref, (status, text) in FAULTS.items():
        cls = resolve_backend(ref)
        fmt = cls.formats[0]
        r = rows[(fmt, cls.name)]
        assert r["status"] == status and text in r["reason"], (ref, r["status"], r["reason"])
        assert "\n" not in r["reason"]
    for key in (("onnx", "onnxruntime"), ("tflite", "litert")):
        assert rows[key]["status"] == "ok" and rows[key]["p50_ms"] > 0 and rows[key]["dmne"] is not None


def test_the_report_counts_the_failures(bench):
    note = failure_summary({"rows": bench["rows"]})
    # an engine that cannot run the file is a failed row (no known limit names it); a missing backend is skipped
    assert "7 rows failed" in note and "1 row skipped" in note, note
    from harness.gate.coverage import coverage
    cov = coverage(bench["rows"])
    rows = bench["rows"]
    numbers = [r for r in rows if r["status"] == "ok" or r.get("failures")]     # measured: ok or off its bounds
    assert cov["planned"] == len(rows) and cov["measured"] == len(numbers) == 5, cov
    assert {m["why"][:11] for m in cov["missing"]} >= {"crashed: si", "timeout aft", "unsupported"}
