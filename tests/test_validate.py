"""`blendbench validate` on all eight variants of the tiny registered model.

Every variant passes on its primary runtime; wrong numbers on a runtime that
loads the file fail there with the numbers; thresholds come from a TOML file;
bad input is one clear error line (exit 2).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from harness.cli import main
from harness.gate.validate import format_table, validate_dir
from harness.gate.bounds import check_bounds, load_thresholds
from models.errors import BadInput

MODEL = "blendshapes-tiny"
TINY_BOUNDS = Path(__file__).with_name("tiny_thresholds.toml")


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("art8")
    export_all(out, [MODEL], calib_n=32, progress=False)
    return out


@pytest.fixture(scope="module")
def result(artifacts, tmp_path_factory):
    return validate_dir(artifacts, n=16, backends=["onnxruntime", "litert", "tflite-runtime"],
                        report_dir=tmp_path_factory.mktemp("reports"), config=TINY_BOUNDS)


def test_every_variant_passes_on_its_primary_runtime(result):
    rows = {(e["name"], e["runtime"]): e for e in result["variants"]}
    primary = {"onnx": "onnxruntime", "tflite": "litert"}
    seen = set()
    for (name, runtime), e in rows.items():
        if runtime == primary[e["format"]]:
            assert e["passed"] is True, (name, e["reason"])
            assert e["max_abs"] is not None and e["dmne_clean"] is not None and e["dmne_noisy"] is not None
            seen.add((e["format"], e["precision"]))
    assert len(seen) == 8
    fp32 = rows[(f"{MODEL}.onnx.fp32", "onnxruntime")]
    assert [c["metric"] for c in fp32["checks"]] == ["max_abs", "coef_p99", "rot_p99_deg", "dmne_clean",
                                                      "dmne_noisy"]       # no point_p99_px: no points output
    assert fp32["checks"][0]["threshold"] == 1e-4 and fp32["max_abs"] < 1e-5
    assert fp32["coef_p99"] < 1e-5 and fp32["rot_p99_deg"] < 1e-3 and fp32["task"]["coef_p99"]["output"] == "blendshapes"
    assert fp32["limiting"]["metric"] in {c["metric"] for c in fp32["checks"]}


def test_tflite_runtime_rows_are_reported_not_hidden(result):
    rows = [e for e in result["variants"] if e["runtime"] == "tflite-runtime"]
    assert len(rows) == 4
    for e in rows:
        if e["status"] == "skipped":
            assert "setup-runtimes" in e["reason"] and e["passed"] is None
            assert os.environ.get("CI") != "true", f"CI=true: tflite-runtime, a promised backend, is missing: {e['reason']}"
        elif e["status"] == "failed":                 # e.g. int8-static: INT8 SQRT unsupported in 2.14
            assert e["passed"] is False and "cannot load" in e["reason"]
            assert e["gating"] is False and e["primary"] is False
            assert f"| {e['name']} | tflite-runtime |" in format_table(result)
            assert "FAIL (secondary: cannot run)" in format_table(result)
        else:
            assert e["max_abs"] is not None and e["passed"] in (True, False)
            assert e["gating"] is (e["passed"] is False)      # wrong numbers fail the run on any runtime
    assert result["passed"] is not any(e["gating"] for e in result["variants"])


def test_validation_runs_on_the_named_runtimes_only():
    from harness.backends import BACKENDS, validation_runtimes
    from doubles import SkewedBackend
    assert [c.name for c in validation_runtimes("onnx")] == ["onnxruntime"]
    assert [c.name for c in validation_runtimes("tflite")] == ["litert", "tflite-runtime"]
    assert validation_runtimes("onnx", ["opencl-opencv", "onnxruntime"]) == [BACKENDS["onnxruntime"]]
    assert validation_runtimes("tflite", [SkewedBackend]) == [SkewedBackend]


def test_table_names_variant_runtime_metric_value_threshold(result):
    table = format_table(result)
    assert table.startswith("| variant | runtime | bytes | max abs | coef p99 (worst) | rot p99 (°) |")
    assert f"| {MODEL}.tflite.fp32 | litert |" in table and "closest to its bound" in table
    assert table.splitlines()[-1].startswith(("PASSED: ", "FAILED: "))


def test_cli_json_exit_codes_and_config(artifacts, tmp_path, capsys):
    rc = main(["validate", str(artifacts), "--json", "--backend", "onnxruntime", "--n", "8",
               "--report-dir", str(tmp_path / "rep"), "--config", str(TINY_BOUNDS)])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["passed"] is True and len(doc["variants"]) == 4
    assert {"name", "format", "precision", "runtime", "max_abs", "dmne_clean", "dmne_noisy", "passed"} \
        <= set(doc["variants"][0])
    saved = json.loads((tmp_path / "rep" / "validation.json").read_text())
    assert saved["variants"] == doc["variants"]
    assert "| variant | runtime |" in (tmp_path / "rep" / "validation.md").read_text()
    strict = tmp_path / "strict.toml"
    strict.write_text('[int8-dynamic]\nmax_abs = 1e-9\n')
    rc = main(["validate", str(artifacts), "--backend", "onnxruntime", "--n", "8", "--config", str(strict)])
    out = capsys.readouterr().out
    assert rc == 3
    line = next(ln for ln in out.splitlines() if ln.startswith(f"- {MODEL}.onnx.int8-dynamic on onnxruntime"))
    assert "max_abs " in line and "> 1e-09" in line


def test_wrong_numbers_on_a_runtime_that_loads_the_file_fail_with_numbers(artifacts):
    res = validate_dir(artifacts, n=8, backends=["doubles:SkewedBackend"])
    rows = res["variants"]
    assert len(rows) == 4 and res["passed"] is False
    for e in rows:
        assert e["runtime"] == "test-skewed" and e["status"] == "ok" and e["passed"] is False
        assert e["max_abs"] >= 0.04 and e["dmne_clean"] > 0.5
        assert e["reason"].startswith("accuracy (") and "dmne_clean " in e["reason"]


def test_bad_input_is_one_clear_line(artifacts, tmp_path, capsys):
    broken = tmp_path / "art"
    shutil.copytree(artifacts, broken)
    victim = broken / MODEL / "tflite_fp16.tflite"
    victim.write_bytes(victim.read_bytes()[:1000])                 # truncated
    with pytest.raises(BadInput, match="tflite_fp16.tflite.*truncated"):
        validate_dir(broken, n=4)
    assert main(["validate", str(broken)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "tflite_fp16.tflite" in err[0]
    assert main(["validate", str(tmp_path / "nowhere")]) == 2
    assert "manifest not found" in capsys.readouterr().err
    m = json.loads((artifacts / "manifest.json").read_text())
    m["variants"][0]["inputs"][0]["name"] = "image"
    odd = tmp_path / "odd"
    shutil.copytree(artifacts, odd)
    (odd / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BadInput, match=r"onnx_fp32.onnx: ONNX model has inputs \['landmarks'\].*manifest lists \['image'\]"):
        validate_dir(odd, n=4)


def test_thresholds_defaults_override_and_check(tmp_path):
    th = load_thresholds()
    assert th["fp32"] == {"max_abs": 1e-4, "coef_p99": 1e-4, "rot_p99_deg": 0.01, "point_p99_px": 1e-3,
                          "dmne_clean": 0.01, "dmne_noisy": 0.01}
    assert th["fp16"]["dmne_clean"] == 0.02 and th["int8-static"]["dmne_noisy"] == 0.1
    assert th["blendshapes.int8-static"]["coef_p99"] == 0.05 and th["blendshapes.fp16"]["rot_p99_deg"] == 0.2
    cfg = tmp_path / "t.toml"
    cfg.write_text("[fp16]\ndmne_noisy = 0.2\n")
    assert load_thresholds(cfg)["fp16"] == {"coef_p99": 0.01, "rot_p99_deg": 0.2, "dmne_clean": 0.02,
                                            "dmne_noisy": 0.2}
    cfg.write_text("[fp16]\nspeed = 1\n")
    with pytest.raises(BadInput, match="unknown metric 'speed'"):
        load_thresholds(cfg)
    cfg.write_text("[fp16\n")
    with pytest.raises(BadInput, match="not valid TOML"):
        load_thresholds(cfg)
    res = check_bounds({"max_abs": 2e-4, "dmne_clean": float("nan"), "cosine_min": 0.9},
                {"max_abs": 1e-4, "dmne_clean": 1.0, "cosine_min": 0.95})
    assert [c["passed"] for c in res] == [False, False, False]
    assert check_bounds({"max_abs": 0.0}, {"max_abs": 1e-4})[0]["passed"] is True


def test_per_model_thresholds_override_one_model_only(tmp_path):
    from harness.gate.bounds import bounds_for
    th = load_thresholds()
    assert bounds_for(th, "landmarks", "fp32")["max_abs"] == 1e-3        # pixels, not coefficients
    assert bounds_for(th, "blendshapes", "fp32")["max_abs"] == 1e-4
    assert bounds_for(th, "landmarks", "fp16")["point_p99_px"] == 0.1
    assert bounds_for(th, "landmarks", "fp64") is None
    cfg = tmp_path / "t.toml"
    cfg.write_text("[blendshapes.int8-static]\ndmne = 0.5\n")
    assert bounds_for(load_thresholds(cfg), "blendshapes", "int8-static")["dmne_noisy"] == 0.5
    assert bounds_for(load_thresholds(cfg), "landmarks", "int8-static")["dmne_noisy"] == 0.1
    for text, msg in (("[nosuchmodel.fp32]\nmax_abs = 1\n", "unknown table"),
                      ("[landmarks.fp64]\nmax_abs = 1\n", "unknown precision table"),
                      ("[landmarks.fp32]\nspeed = 1\n", r"\[landmarks.fp32\] unknown metric")):
        cfg.write_text(text)
        with pytest.raises(BadInput, match=msg):
            load_thresholds(cfg)


def test_every_check_has_a_why_comment_per_model_table():
    from harness.gate.bounds import DEFAULT_THRESHOLDS
    lines = DEFAULT_THRESHOLDS.read_text().splitlines()
    tables = [i for i, ln in enumerate(lines) if ln.startswith("[")]
    assert {lines[i] for i in tables} >= {f"[{m}.{p}]" for m in ("blendshapes", "landmarks")
                                          for p in ("fp32", "fp16", "int8-dynamic", "int8-static")}
    for i in tables:
        assert lines[i + 1].startswith("#"), f"{lines[i]} has no comment saying why its bounds"


def test_mutated_fp32_files_fail_naming_the_coefficient_and_the_rotation(artifacts, tmp_path):
    """The gate's own mutation check: one coefficient's head channel x 1.2 fails naming that coefficient;
    the rotation head tilted fails naming the rotation error in degrees; the untouched file passes."""
    from harness.gate.mutation import copy_variant, mutate
    from models.face.topology import blendshape_names
    name = f"{MODEL}.onnx.fp32"
    k = blendshape_names().index("jawOpen")
    mutate(artifacts, tmp_path / "coef", name, "blendshapes", channel=k, factor=1.2)
    mutate(artifacts, tmp_path / "rot", name, "rotation6d", channel=1, mix_from=0, amount=0.1)
    copy_variant(artifacts, tmp_path / "control", name)
    runs = {d: validate_dir(tmp_path / d, n=16, backends=["onnxruntime"]) for d in ("coef", "rot", "control")}
    assert runs["control"]["passed"] is True
    coef = runs["coef"]["variants"][0]
    assert runs["coef"]["passed"] is False and "coef_p99" in coef["reason"] and "(jawOpen)" in coef["reason"]
    assert coef["task"]["coef_p99"]["worst"] == "jawOpen"
    rot = runs["rot"]["variants"][0]
    assert runs["rot"]["passed"] is False and "rot_p99_deg" in rot["reason"] and "°" in rot["reason"]
    assert rot["rot_p99_deg"] > 0.1                    # 30x the fp32 bound
    assert "(jawOpen)" in format_table(runs["coef"]) and "rot_p99_deg" in format_table(runs["rot"])
