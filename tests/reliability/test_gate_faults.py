"""The gate's own fault matrix: each way the gate could say PASS for what it did not measure, injected on
purpose, and caught by the right verdict and exit code (docs/reliability.md, "The gate's fault matrix").

Each test names its fault; the import and compare faults live beside their commands (tests/test_import.py:
an NCHW landmark file; tests/test_compare.py: a one-repeat compare) and are listed in the same table.
"""
from __future__ import annotations

import pytest

from harness.exitcodes import GATE_FAILURE
from harness.gate.coverage import coverage
from harness.timing.bench import run_bench

QUICK = dict(threads=(1,), quick=True, timeout=20, progress=False, protocol={"min_runs": 10, "min_s": 0.02})


def _one(res: dict, backend: str, threads: int = 1, fmt: str = "onnx") -> dict:
    return next(r for r in res["rows"] if r["backend"] == backend and r["threads"] == threads and r["format"] == fmt)


def _limit(tmp_path, backend: str, feature: str, error: str) -> str:
    p = tmp_path / "limits.toml"
    p.write_text(f'[[limit]]\nbackend = "{backend}"\nversion = "*"\nvariants = ["*.onnx.fp32"]\n'
                 f'feature = "{feature}"\nerror = "{error}"\nwhy = "a test limit"\n')
    return str(p)


def _an_op_of(art) -> str:
    from harness.gate.known_limits import file_features
    return sorted(f for f in file_features(next(art.rglob("*.onnx")), "onnx") if f.startswith("op:"))[0]


def test_an_engine_error_no_known_limit_names_fails_the_row(tiny_artifacts):
    res = run_bench(tiny_artifacts, backends=["doubles:UnsupportedBackend", "doubles:CrashingBackend"], n_eval=8,
                    **QUICK)
    for name in ("test-unsupported", "test-crash"):
        row = _one(res, name)
        assert row["status"] == "failed" and row["engine_error"], row
    cov = coverage(res["rows"])
    assert cov["measured"] == 0 and cov["planned"] == len(res["rows"]) == len(cov["missing"])


def test_a_known_limited_row_whose_error_changed_fails(tiny_artifacts, tmp_path):
    lim = _limit(tmp_path, "test-crash", _an_op_of(tiny_artifacts), "cv2.error at x.cpp in f")   # not a SIGSEGV
    row = _one(run_bench(tiny_artifacts, backends=["doubles:CrashingBackend"], n_eval=8, known_limits=lim,
                         **QUICK), "test-crash")
    assert row["status"] == "failed" and "error changed" in row["reason"] and row["engine_error"] == "signal SIGSEGV"


def test_the_matching_known_limit_excuses_the_crash_and_says_so(tiny_artifacts, tmp_path):
    lim = _limit(tmp_path, "test-crash", _an_op_of(tiny_artifacts), "signal SIGSEGV")
    row = _one(run_bench(tiny_artifacts, backends=["doubles:CrashingBackend"], n_eval=8, known_limits=lim,
                         **QUICK), "test-crash")
    assert row["status"] == "unsupported" and row["known_limit"]["error"] == "signal SIGSEGV"


def test_an_accuracy_failure_in_the_range_an_old_limit_covered_is_never_excused(tiny_artifacts, tmp_path):
    from models.errors import BadInput
    from harness.gate.known_limits import load_known_limits
    old = tmp_path / "old.toml"
    old.write_text('[[limit]]\nbackend = "test-skewed"\nversion = "*"\nvariants = ["*"]\n'
                   'reason = "accuracy \\\\(max_abs 0\\\\.0"\nwhy = "off by a little"\n')
    with pytest.raises(BadInput, match="not accepted"):
        load_known_limits(old)
    lim = _limit(tmp_path, "test-skewed", _an_op_of(tiny_artifacts), "signal SIGSEGV")
    res = run_bench(tiny_artifacts, backends=["doubles:SkewedBackend"], n_eval=8, known_limits=lim, **QUICK)
    row = _one(res, "test-skewed", fmt="tflite")
    assert row["status"] == "failed" and row["failures"] and row["reason"].startswith("accuracy (")


def test_wrong_numbers_on_one_sample_in_ten_at_two_threads_only_fail_their_row(tiny_artifacts):
    res = run_bench(tiny_artifacts, backends=["doubles:SomeSamplesThreadSkewedBackend"], threads=(1, 2),
                    quick=True, timeout=30, n_eval=64, progress=False, check_seed=11,
                    protocol={"min_runs": 10, "min_s": 0.02})
    one, two = _one(res, "test-some-samples-skewed", 1), _one(res, "test-some-samples-skewed", 2)
    assert one["status"] == "ok"
    assert two["status"] == "failed" and two["failures"], two.get("reason")
    assert two["check_seed"] == 11


def test_a_partial_fallback_with_wrong_numbers_is_partial_and_then_failed(tiny_artifacts):
    row = _one(run_bench(tiny_artifacts, backends=["doubles:PartialWrongBackend"], n_eval=8, **QUICK),
               "test-partial-wrong")
    assert row["status"] == "failed" and row["failures"], row.get("reason")
    assert row["opencl"]["ran_on_opencl"] is True


def test_a_partial_fallback_is_never_an_ok_row():
    from harness.gate.row_checks import device_proof
    row = {"status": "ok", "reason": ""}
    device_proof(row, {"platform": "p", "device": "d", "ran_on_opencl": True, "target": "OPENCL",
                       "evidence": {"layers": 221, "layer_targets": {"OCV/OCL": 221}, "cpu_fallback_layers": 70,
                                    "cpu_fallback_layer_types": {"Concat": 70}}})
    assert row["status"] == "partial" and row["reason"].startswith("partial: 70 of 221 layers on the CPU")


def test_a_nightly_with_a_failed_row_exits_gate_failure_and_says_coverage_first(tmp_path):
    from harness.nightly import run_summary
    rows = [{"status": "ok", "variant": "a", "backend": "b", "threads": 1},
            {"status": "failed", "variant": "a", "backend": "c", "threads": 1, "reason": "unsupported: no kernel"}]
    res = {"report": {"run_id": "r", "rows": rows}, "comparison": None, "failed_steps": [], "seconds": 1.0,
           "run_dir": tmp_path}
    line, status = run_summary(res)
    assert line.startswith("measured 1 of 2 planned rows") and status == GATE_FAILURE
