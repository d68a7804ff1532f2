"""`blendbench selftest`: the gate must fail mutated copies of a tiny model's fp32 ONNX file (and pass the
unchanged one); the regression check's power is measured on a small synthetic history."""
from __future__ import annotations

import json

import pytest

from harness.cli import main
from harness.gate.mutation import _judged, mutations, selftest_table
from harness.history.store import History
from test_history import make_run

MODEL = "blendshapes-tiny"


@pytest.fixture(scope="module")
def fp32_artifacts(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("art-fp32")
    export_all(out, [MODEL], variants="onnx.fp32", calib_n=16, progress=False)
    return out


def test_every_mutation_of_the_fp32_file_is_caught(fp32_artifacts, tmp_path, capsys):
    rc = main(["selftest", "gate", str(fp32_artifacts), "--n", "8", "--keep", str(tmp_path / "copies"),
               "--json", str(tmp_path / "gate.json")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "| blendshapes: jawOpen x1.2 | /coef_head/Conv: channel 25 x 1.2 | yes | FAIL: " in out
    assert "(jawOpen)" in out and "rot_p99_deg" in out
    assert "| (control: unchanged copy, must pass) | unchanged copy | ok | PASS |" in out
    assert out.strip().splitlines()[-1] == "PASSED: 2 of 2 mutations caught; control passed"
    doc = json.loads((tmp_path / "gate.json").read_text())
    assert [r["caught"] for r in doc["rows"]] == [True, True, True] and doc["variant"] == f"{MODEL}.onnx.fp32"
    assert sorted(p.name for p in (tmp_path / "copies").iterdir()) == ["control", "mutation-1", "mutation-2"]


def _entry(passed: bool, failed=(), worst=None) -> dict:
    return {"passed": passed, "status": "ok", "reason": "" if passed else "accuracy (...)",
            "checks": [{"metric": m, "passed": False} for m in failed] + [{"metric": "dmne_clean", "passed": True}],
            "task": {"coef_p99": {"output": "blendshapes", "worst": worst}} if worst else {}}


def test_a_gate_that_misses_or_blames_the_wrong_output_is_not_caught():
    from models.registry import get_model
    coef, rot = mutations(get_model(MODEL))
    assert coef["kw"] == {"channel": 25, "factor": 1.2} and coef["worst"] == "jawOpen"
    assert rot["kw"] == {"channel": 1, "mix_from": 0, "amount": 0.1}
    assert _judged(coef, _entry(False, ["coef_p99"], "jawOpen"))["caught"] is True
    assert _judged(coef, _entry(True))["caught"] is False                       # the gate let it through
    wrong = _judged(coef, _entry(False, ["coef_p99"], "eyeBlinkLeft"))          # failed, naming another one
    assert wrong["caught"] is False and "expected coef_p99 / coef_max naming jawOpen" in wrong["verdict"]
    assert _judged(rot, _entry(False, ["dmne_clean"]))["caught"] is False       # failed, not on the rotation
    assert _judged(None, _entry(False, ["max_abs"]))["caught"] is False         # the control failed: a false alarm
    res = {"variant": "x.onnx.fp32", "n": 8, "backends": ["onnxruntime"], "passed": False, "rows": [
        {"mutation": coef["name"], "output": "blendshapes", "node": "/h", "change": "c", "caught": False,
         "verdict": "PASS"},
        {"mutation": "(control)", "output": "", "node": "", "change": "unchanged copy", "caught": False,
         "verdict": "FAIL: accuracy (max_abs ...)"}]}
    table = selftest_table(res)
    assert "| **NO** | PASS |" in table and "**FALSE ALARM**" in table
    assert table.splitlines()[-1].startswith("FAILED: 0 of 1 mutations caught; control FAILED")
    skipped = {**res, "rows": [{**res["rows"][0], "caught": None, "change": "not mutated", "verdict": "skipped: x"},
                               {**res["rows"][1], "caught": True}]}         # e.g. the detector: two heads per output
    assert selftest_table(skipped).splitlines()[-1].startswith("FAILED: no output of this file could be mutated")


def test_gate_selftest_bad_input_is_one_line(fp32_artifacts, tmp_path, capsys):
    assert main(["selftest", "gate", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "manifest" in err[0]
    assert main(["selftest", "gate", str(fp32_artifacts), "--variant", "nope.onnx.fp32"]) == 2
    assert "no ONNX fp32 variant 'nope.onnx.fp32'" in capsys.readouterr().err
    assert main(["selftest", "gate", str(fp32_artifacts), "--coefficient", "noSuchShape"]) == 2
    assert "unknown coefficient 'noSuchShape'" in capsys.readouterr().err


@pytest.fixture
def history(tmp_path):
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        for i in range(4):
            h.store_run(make_run(f"r0{i}", seed=i, sd=0.02))
    return db


def test_regression_power_on_a_synthetic_history(history, tmp_path, capsys):
    rc = main(["selftest", "regression-power", "--db", str(history), "-k", "3", "--slowdown", "2.0",
               "--json", str(tmp_path / "power.json")])
    out = capsys.readouterr().out
    assert rc == 0
    assert out.startswith("regression power on 4 stored runs of ")
    assert "| measure | hits / trials | rate | 95 % interval (Wilson) |" in out
    doc = json.loads((tmp_path / "power.json").read_text())
    assert doc["aa_rows"][1] == 16 and doc["caught"] == [16, 16]                # 4 runs x 4 rows, x2: all caught
    assert "| one row x2 caught | 16 / 16 | 100.0 % |" in out
    assert "| one row x2 caught: onnxruntime t=1 | 8 / 8 |" in out
    assert doc["aa_runs"][0] <= 1                                               # A/A: at most one run alarms
    assert [r["baseline"] for r in doc["per_run"]][0] == ["r02", "r01", "r00"]  # the others, newest first
    assert set(doc["noise"]["classes"]) == {"onnxruntime t=1", "onnxruntime t=2"}


def test_regression_power_trials_and_bad_input(history, capsys):
    assert main(["selftest", "regression-power", "--db", str(history), "--trials", "6", "--last", "3",
                 "--json", "/dev/null"]) == 0
    out = capsys.readouterr().out
    assert "regression power on 3 stored runs" in out and " / 6 |" in out      # 6 slowed rows in all
    assert main(["selftest", "regression-power", "--db", str(history), "--runs", "r00,r99"]) == 2
    assert "no stored full run r99" in capsys.readouterr().err
    assert main(["selftest", "regression-power", "--db", str(history), "--last", "1"]) == 2
    assert "needs at least 2" in capsys.readouterr().err
    assert main(["selftest", "regression-power", "--db", str(history), "--slowdown", "0.9"]) == 2
    assert "--slowdown 0.9" in capsys.readouterr().err
