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
    "doubles:UnsupportedBackend": ("skipped", "skipped: unsupported: test engine has no kernel"),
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
    assert "6 rows failed" in note and "2 rows skipped" in note, note
