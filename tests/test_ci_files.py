"""CI files (harness.report.ci): the --junit XML parses back (ElementTree and junitparser) with one testcase per
row and the structured reasons as failure messages; the --summary-md file starts with the verdict and counts;
a bad path is one clear line (exit 2) before any work; and one `blendbench validate --junit` run end to end."""
from __future__ import annotations

import copy
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from harness.cli import main
from harness.gate.bounds import reason_text
from harness.report.ci import MAX_TABLE_ROWS, ci_cases, junit_xml, summary_md, verdict_line, write_ci_files
from test_report import synthetic_report

MODEL = "blendshapes-tiny"
TINY_BOUNDS = Path(__file__).with_name("tiny_thresholds.toml")
ACC = [{"metric": "coef_p99", "value": 0.082, "bound": 0.05, "op": "<=", "output": "blendshapes",
        "worst": "eyeBlinkLeft"},
       {"metric": "cosine_min", "value": 0.91, "bound": 0.99, "op": ">=", "output": None, "worst": None}]


def _entry(name: str, runtime: str, passed, *, gating: bool = True, failures=(), reason: str = "") -> dict:
    status = "skipped" if passed is None else "ok" if passed or failures else "failed"
    return {"name": name, "model": MODEL, "format": name.split(".")[1], "precision": name.split(".")[2],
            "runtime": runtime, "status": status, "reason": reason, "passed": passed, "gating": gating,
            "primary": runtime in ("onnxruntime", "litert"), "failures": list(failures),
            "max_abs": None if status != "ok" else 1e-6}


def validate_result() -> dict:
    """A small validate result: a pass, an accuracy failure, a primary that cannot load the file, a secondary
    that cannot (not gating) and a missing runtime."""
    e = [_entry(f"{MODEL}.onnx.fp32", "onnxruntime", True),
         _entry(f"{MODEL}.onnx.int8-dynamic", "onnxruntime", False, failures=ACC, reason=reason_text(ACC)),
         _entry(f"{MODEL}.tflite.fp16", "litert", False, reason="cannot load: truncated flatbuffer\nat offset 1000"),
         _entry(f"{MODEL}.tflite.int8-static", "tflite-runtime", False, gating=False,
                reason="cannot load: Type INT8 is unsupported by op Sqrt"),
         _entry(f"{MODEL}.tflite.fp32", "tflite-runtime", None, reason="skipped: run blendbench setup-runtimes")]
    return {"passed": False, "n": 8, "seed": 7, "variants": e}


def nightly_report() -> dict:
    """tests/test_report.py's synthetic report plus an accuracy failure, an unsupported, a fallback and a lost
    row, wall seconds on the measured rows, and a failed validate step."""
    rep = synthetic_report()
    for r in rep["rows"]:
        if r["status"] == "ok":
            r["bench_s"] = 1.5
    base = next(r for r in rep["rows"] if r["status"] == "ok")
    rep["rows"] += [
        {**base, "threads": 4, "status": "failed", "failures": ACC, "reason": reason_text(ACC)},
        {**base, "backend": "opencl-opencv", "status": "unsupported", "reason": "unsupported (known: no int8 conv)"},
        {**base, "backend": "opencl-tinygrad", "status": "fallback", "reason": "fallback: ran on CPU"},
        {**base, "backend": "litert", "status": "lost", "reason": "device host died"}]
    rep["validation"] = validate_result()
    rep["steps"] = [{"name": "validate", "status": "failed", "seconds": 3.25,
                     "detail": "validation failed for 2 of 5 variant checks"},
                    {"name": "bench", "status": "ok", "seconds": 1.0}]
    return rep


def _cases_by_name(path: Path) -> dict[str, ET.Element]:
    suite = ET.parse(path).getroot().find("testsuite")
    return {f"{c.get('classname')}/{c.get('name')}": c for c in suite.iter("testcase")}


def _junitparser_cases(path: Path) -> list:
    from junitparser import JUnitXml
    return [case for suite in JUnitXml.fromfile(str(path)) for case in suite]


def test_validate_junit_has_one_case_per_entry_and_the_structured_reasons(tmp_path):
    res = validate_result()
    path = write_ci_files(res, junit=tmp_path / "validate.xml", suite="blendbench validate")[0]
    suite = ET.parse(path).getroot().find("testsuite")
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("5", "2", "2")
    cases = _cases_by_name(path)
    assert len(cases) == len(res["variants"])
    acc = cases[f"{MODEL}/{MODEL}.onnx.int8-dynamic on onnxruntime t=1"].find("failure")
    assert acc.get("message") == reason_text(ACC) == \
        "accuracy (coef_p99 0.082 > 0.05 (eyeBlinkLeft); cosine_min 0.91 < 0.99)"
    assert acc.get("type") == "accuracy" and acc.text.splitlines()[0] == "coef_p99 0.082 > 0.05 (eyeBlinkLeft)"
    load = cases[f"{MODEL}/{MODEL}.tflite.fp16 on litert t=1"].find("failure")
    assert load.get("message") == "cannot load: truncated flatbuffer" and "at offset 1000" in load.text
    secondary = cases[f"{MODEL}/{MODEL}.tflite.int8-static on tflite-runtime t=1"]
    assert secondary.find("failure") is None and "not gating" in secondary.find("skipped").get("message")
    assert cases[f"{MODEL}/{MODEL}.onnx.fp32 on onnxruntime t=1"].find("*") is None      # passed: no child

    parsed = _junitparser_cases(path)
    assert len(parsed) == 5
    failed = {c.name: c.result[0].message for c in parsed if c.is_failure}
    assert failed[f"{MODEL}.onnx.int8-dynamic on onnxruntime t=1"] == reason_text(ACC)
    assert sum(c.is_skipped for c in parsed) == 2 and sum(c.is_passed for c in parsed) == 1


def test_nightly_junit_rows_then_failed_steps(tmp_path):
    rep = nightly_report()
    path = tmp_path / "ci" / "nightly.xml"          # the folder is made
    write_ci_files(rep, junit=path, suite="blendbench nightly")
    root = ET.parse(path).getroot()
    suite = root.find("testsuite")
    testcases = list(suite.iter("testcase"))
    assert len(testcases) == len(rep["rows"]) + 1 == int(suite.get("tests"))
    assert suite.find("properties/property").get("value") == rep["run_id"]
    steps = [c for c in testcases if c.get("classname") == "nightly.steps"]
    assert [c.get("name") for c in steps] == ["validate"] and steps[0].get("time") == "3.250"
    assert steps[0].find("failure").get("message") == "validation failed for 2 of 5 variant checks"
    assert f"{MODEL}.onnx.int8-dynamic on onnxruntime: {reason_text(ACC)}" in steps[0].find("failure").text
    rows = [c for c in testcases if c.get("classname") != "nightly.steps"]
    assert {c.get("classname") for c in rows} == {"blendshapes"}
    assert rows[0].get("name") == "blendshapes.onnx.fp32 on onnxruntime t=1" and rows[0].get("time") == "1.500"
    messages = {c.get("name"): c.find("failure").get("message") for c in rows if c.find("failure") is not None}
    assert messages["blendshapes.onnx.fp32 on onnxruntime t=4"] == reason_text(ACC)
    assert messages["blendshapes.tflite.fp32 on litert t=2"] == "worker crashed: signal 11 (SIGSEGV)"
    assert messages["blendshapes.onnx.fp32 on litert t=1"] == "device host died"      # lost: fails the run
    want_failed = sum(r["status"] in ("failed", "lost") for r in rep["rows"]) + 1
    assert int(suite.get("failures")) == len(messages) + 1 == want_failed
    skipped = {c.get("name"): c.find("skipped").get("message") for c in rows if c.find("skipped") is not None}
    assert skipped["blendshapes.onnx.fp32 on opencl-opencv t=1"] == "unsupported (known: no int8 conv)"
    assert skipped["blendshapes.onnx.fp32 on opencl-tinygrad t=1"] == "fallback: ran on CPU"
    assert "skipped: tflite-runtime side venv not set up" in skipped.values()
    assert int(suite.get("skipped")) == len(skipped)

    parsed = _junitparser_cases(path)
    assert len(parsed) == len(testcases)
    assert {c.name: c.result[0].message for c in parsed if c.is_failure} == {**messages, "validate": steps[0].find(
        "failure").get("message")}


def test_xml_holds_any_reason_and_rows_of_several_devices_stay_apart(tmp_path):
    rep = synthetic_report()
    rep["rows"][0].update(status="failed", reason="worker crashed:\x1b[31m \x00\n<stderr> & \"quotes\"")
    rep["rows"] = rep["rows"] + [{**r, "device": "pi5"} for r in copy.deepcopy(rep["rows"])]
    for r in rep["rows"][: len(rep["rows"]) // 2]:
        r["device"] = "x86"
    path = tmp_path / "odd.xml"
    write_ci_files(rep, junit=path)
    names = [c.get("name") for c in ET.parse(path).getroot().iter("testcase")]
    assert len(names) == len(set(names)) == len(rep["rows"]) and names[0].endswith(" [x86]")
    msg = ET.parse(path).getroot().find(".//failure").get("message")
    assert msg == "worker crashed:?[31m ?"                 # first line only, as text XML 1.0 can hold
    assert "<stderr> & \"quotes\"" in ET.parse(path).getroot().find(".//failure").text
    assert len(_junitparser_cases(path)) == len(rep["rows"])


def test_summary_first_line_counts_and_table(tmp_path):
    rep = nightly_report()
    md = summary_md(rep).splitlines()
    n_rows, n_failed = len(rep["rows"]), sum(r["status"] in ("failed", "lost") for r in rep["rows"])
    n_measured = sum(r["status"] == "ok" or bool(r.get("failures")) for r in rep["rows"])   # gate.coverage's rule
    assert md[0] == (f"FAILED: {n_failed} of {n_rows} rows failed; failed step: validate; "
                     f"measured {n_measured} of {n_rows} planned rows")
    assert "| variant | backend | threads | reason |" in md
    assert f"| blendshapes.onnx.fp32 | onnxruntime | 4 | {reason_text(ACC)} |" in md
    assert any(line.startswith(f"not measured ({n_rows - n_measured}): ") and
               "× skipped: tflite-runtime side venv not set up" in line for line in md)

    gone = {"variant": "v", "backend": "b", "threads": 1, "status": "skipped"}
    rep["coverage"] = {"planned": 162, "measured": 120, "failed": 3, "known_limits": 0,
                       "missing": [{**gone, "why": "backend not installed"}] * 41 + [{**gone, "why": ""}]}
    md = summary_md(rep).splitlines()
    assert md[0].endswith("; measured 120 of 162 planned rows")
    assert "not measured (42): 41 × backend not installed; 1 × skipped" in md

    assert verdict_line(validate_result()) == "FAILED: 2 of 5 rows failed; measured 2 of 5 planned rows"
    ok = {"passed": True, "variants": [e for e in validate_result()["variants"] if e["passed"] is not False]}
    assert verdict_line(ok) == "PASSED: 0 of 2 rows failed; measured 1 of 2 planned rows"
    clean = synthetic_report()
    clean["rows"] = [r for r in clean["rows"] if r["status"] == "ok"]
    clean["comparison"] = {"regressions": [{"row": "x"}], "summary": "1 regression: x 20% slower"}
    assert verdict_line(clean).startswith("REGRESSION: 0 of ")


def test_summary_stays_short_with_many_failures():
    rep = synthetic_report()
    base = rep["rows"][0]
    rep["rows"] = [{**base, "threads": t, "status": "failed", "reason": f"crash {t} | pipe\nsecond line"}
                   for t in range(1, 200)]
    md = summary_md(rep)
    lines = md.splitlines()
    assert lines[0].startswith("FAILED: 199 of 199 rows failed") and len(lines) <= 42
    assert sum(line.startswith("| blendshapes.") for line in lines) == MAX_TABLE_ROWS
    assert "crash 1 \\| pipe |" in md and "second line" not in md and "169 more failed rows" in md
    assert len(ci_cases(rep)) == 199


def test_bad_ci_paths_are_one_clear_line_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    seen = []
    for argv in (["validate", str(tmp_path / "nowhere"), "--junit", str(blocker / "out.xml")],
                 ["bench", str(tmp_path / "nowhere"), "--summary-md", str(blocker / "s.md")],
                 ["nightly", "--junit", str(tmp_path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --") and "manifest" not in err[0], err
        seen.append(err[0])
    assert "is not a folder" in seen[0] and "is not a folder" in seen[1] and "is a folder" in seen[2]


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("ci-art")
    export_all(out, [MODEL], calib_n=32, variants="onnx.fp32,onnx.int8-dynamic", progress=False)
    return out


def test_validate_cli_writes_junit_and_summary(artifacts, tmp_path, capsys):
    junit, md = tmp_path / "junit.xml", tmp_path / "summary.md"
    strict = tmp_path / "strict.toml"
    strict.write_text('[int8-dynamic]\nmax_abs = 1e-9\n')
    rc = main(["validate", str(artifacts), "--backend", "onnxruntime", "--n", "8", "--config", str(strict),
               "--json", "--junit", str(junit), "--ci-summary", str(md)])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 3 and len(doc["variants"]) == 2
    bad = next(e for e in doc["variants"] if e["precision"] == "int8-dynamic")
    parsed = {c.name: c for c in _junitparser_cases(junit)}
    assert set(parsed) == {f"{MODEL}.onnx.fp32 on onnxruntime t=1", f"{MODEL}.onnx.int8-dynamic on onnxruntime t=1"}
    case = parsed[f"{MODEL}.onnx.int8-dynamic on onnxruntime t=1"]
    assert case.classname == MODEL and case.is_failure
    assert case.result[0].message == reason_text(bad["failures"]) == bad["reason"]
    assert parsed[f"{MODEL}.onnx.fp32 on onnxruntime t=1"].is_passed
    assert md.read_text().splitlines()[0] == "FAILED: 1 of 2 rows failed; measured 2 of 2 planned rows"
