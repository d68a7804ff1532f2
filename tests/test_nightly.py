"""The nightly library (harness/nightly.py) behind the thin ``blendbench nightly`` command."""
from __future__ import annotations

import dataclasses
from pathlib import Path

from harness.cli import build_parser
from harness.nightly import NightlyOptions, run_summary


def test_cli_defaults_are_the_library_defaults():
    args = build_parser("nightly").parse_args(["nightly"])
    assert NightlyOptions.from_namespace(args) == NightlyOptions()
    assert {f.name for f in dataclasses.fields(NightlyOptions)} <= set(vars(args))


def _result(failed=(), regressions=()):
    return {"report": {"run_id": "r1", "rows": []}, "run_dir": Path("/x/r1"), "failed_steps": list(failed),
            "comparison": {"regressions": list(regressions), "summary": f"{len(regressions)} regression(s)"},
            "seconds": 3.2}


def test_summary_exit_codes_clean_regression_gate_failure():
    line, status = run_summary(_result())
    assert status == 0 and line.startswith("measured 0 of 0 planned rows: nightly r1: OK - 0 regression(s);") and "report /x/r1/report.html" in line
    line, status = run_summary(_result(failed=["bench"]))
    assert status == 3 and "FAIL - failed steps: bench" in line                    # gate failure
    line, status = run_summary(_result(regressions=[{"row": 1}]))
    assert status == 1 and "FAIL - 1 regression(s)" in line                        # regression only
    res = _result(regressions=[{"row": 1}])
    res["report"]["rows"] = [{"status": "failed"}, {"status": "unsupported"}, {"status": "ok"}]
    line, status = run_summary(res)
    assert status == 3 and "1 row(s) failed" in line                               # a failed row wins over 1


def test_json_verdict_and_list_options():
    from harness.nightly import json_verdict
    doc = json_verdict(_result(regressions=[{"row": 1}]), "line", 1)
    assert doc["status"] == "FAIL" and doc["exit_code"] == 1 and doc["report"] == "/x/r1/report.json"
    args = build_parser("nightly").parse_args(["nightly", "--backends", "litert,torch", "onnxruntime",
                                               "--threads", "1,2", "--models", "blendshapes", "--json",
                                               "--config", "t.toml", "--no-baselines"])
    opts = NightlyOptions.from_namespace(args)
    assert opts.backends == ["litert", "torch", "onnxruntime"] and opts.threads == [1, 2]
    assert opts.models == ["blendshapes"] and opts.config == "t.toml" and opts.baselines is False
