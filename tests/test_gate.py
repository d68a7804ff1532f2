"""The gate's own pieces: per-output metrics, the reference checkpoint, row checks, known limits,
latency pooling."""
from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import torch

from harness.gate.output_metrics import rotation_angle_deg, task_metrics
from harness.gate.known_limits import apply_known_limits, load_known_limits
from harness.gate.row_checks import accuracy, device_proof
from harness.gate.validate import validate_dir
from harness.gate.bounds import load_thresholds
from models.errors import BadInput
from models.registry import TensorSpec

MODEL = "blendshapes-tiny"


def _r6(deg: float) -> np.ndarray:
    """6D of a rotation by ``deg`` about z (first two columns, column-major)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, s, 0.0, -s, c, 0.0]])


def test_rotation_error_is_the_geodesic_angle_in_degrees():
    assert rotation_angle_deg(_r6(0), _r6(10))[0] == pytest.approx(10.0, abs=1e-6)
    assert rotation_angle_deg(_r6(30) * 3.0, _r6(-15))[0] == pytest.approx(45.0, abs=1e-6)   # scale-free


def test_task_metrics_name_the_worst_coefficient_and_nan_fails():
    outs = (TensorSpec("blendshapes", (1, 4), kind="coefficients", labels=("a", "b", "c", "d")),
            TensorSpec("rotation6d", (1, 6), kind="rotation6d"), TensorSpec("landmarks", (1, 5, 3), kind="points"))
    rng = np.random.default_rng(0)
    ref = {"blendshapes": rng.random((100, 4)), "rotation6d": np.repeat(_r6(0), 100, 0),
           "landmarks": rng.random((100, 5, 3)) * 256}
    out = {k: v.copy() for k, v in ref.items()}
    out["blendshapes"][:, 2] += 0.2
    out["rotation6d"] = np.repeat(_r6(3), 100, 0)
    out["landmarks"][..., 0] += 0.5
    m = task_metrics(outs, ref, out)
    assert m["coef_p99"] == pytest.approx(0.2) and m["task"]["coef_p99"]["worst"] == "c"
    assert m["rot_p99_deg"] == pytest.approx(3.0, abs=1e-6) and m["point_p99_px"] == pytest.approx(0.5)
    out["blendshapes"][0, 0] = np.nan
    assert math.isnan(task_metrics(outs, ref, out)["coef_p99"])


def test_a_row_outside_its_bounds_fails_with_the_metric_and_a_fallback_row_is_labelled():
    th = load_thresholds()
    outs = (TensorSpec("blendshapes", (1, 52), kind="coefficients"), TensorSpec("rotation6d", (1, 6), kind="rotation6d"))
    row = {"model": "blendshapes", "precision": "int8-static", "status": "ok", "reason": ""}
    m = {"max_abs": 0.3, "dmne": 0.02, "dmne_noisy": 0.01, "coef_p99": 0.12, "rot_p99_deg": 0.5,
         "task": {"coef_p99": {"output": "blendshapes", "worst": "jawOpen"}}}
    accuracy(row, m, th, outs)
    assert row["status"] == "failed" and row["reason"] == "accuracy (coef_p99 0.12 > 0.05 (jawOpen))"
    assert row["limiting"]["metric"] == "coef_p99"
    r = {"status": "ok", "reason": "", "backend": "opencl-opencv"}
    device_proof(r, {"platform": "Portable Computing Language", "device": "cpu-x", "ran_on_opencl": False,
                     "target": "OPENCL", "evidence": {"layers": 9, "layer_targets": {"OCV/CPU": 9},
                                                      "cpu_fallback_layers": 0}})
    assert r["status"] == "fallback" and r["reason"].startswith("fallback: ran on CPU (9 layers on OCV/CPU")
    assert r["opencl"]["platform"] == "Portable Computing Language" and r["opencl"]["ran_on_opencl"] is False


LIMIT = ('[[limit]]\nbackend = "opencl-opencv"\nversion = "4.14.*"\nvariants = ["*.tflite.fp16"]\n'
         'feature = "op:DEQUANTIZE"\nerror = "signal SIGSEGV"\nwhy = "segfaults on fp16 weights"\n')


def _row(variant="landmarks.tflite.fp16", status="failed", error="signal SIGSEGV", **kw):
    return {"variant": variant, "backend": "opencl-opencv", "status": status, "reason": "crashed: signal SIGSEGV",
            "engine_error": error, **kw}


def test_a_known_limit_excuses_only_its_exact_failure_on_a_file_with_its_feature(tmp_path):
    path = tmp_path / "k.toml"
    path.write_text(LIMIT)
    limits = load_known_limits(path)
    fp16 = lambda row: {"op:DEQUANTIZE", "op:CONV_2D"}       # noqa: E731  (the file's features)
    rows = [_row(), _row(status="ok", reason="", engine_error=None), _row(error="cv2.error at x.cpp in f"),
            _row(variant="landmarks.tflite.fp32")]
    apply_known_limits(rows, limits, {"opencl-opencv": "4.14.0.94"}, fp16)
    assert rows[0]["status"] == "unsupported" and rows[0]["reason"] == "unsupported (known: segfaults on fp16 weights)"
    assert rows[0]["known_limit"]["error"] == "signal SIGSEGV"
    assert rows[1]["known_limit_fixed"] == "segfaults on fp16 weights"        # the limit no longer reproduces
    assert rows[2]["status"] == "failed" and "error changed" in rows[2]["reason"]   # another error: a finding
    assert rows[3]["status"] == "failed"                       # a variant no limit names: a new failure
    no_feature = [_row()]
    apply_known_limits(no_feature, limits, {"opencl-opencv": "4.14.0.94"}, lambda row: {"op:CONV_2D"})
    assert no_feature[0]["status"] == "failed"                 # the file lacks what the limit says it has
    other = [_row()]
    apply_known_limits(other, limits, {"opencl-opencv": "4.15.0"}, fp16)
    assert other[0]["status"] == "failed"                      # another engine version: not known
    numbers = [_row(failures=[{"metric": "coef_p99"}])]
    apply_known_limits(numbers, limits, {"opencl-opencv": "4.14.0.94"}, fp16)
    assert numbers[0]["status"] == "failed"                    # numbers that are off are never excused


def test_the_limits_file_refuses_a_message_pattern_an_accuracy_reason_and_a_loose_feature(tmp_path):
    bad = tmp_path / "k.toml"
    for text, match in [('[[limit]]\nbackend = "x"\n', "misses"),
                        (LIMIT.replace('error = "signal SIGSEGV"', 'error = "signal SIGSEGV"\nreason = "crash"'),
                         "not accepted"),
                        (LIMIT.replace('"signal SIGSEGV"', '"accuracy (coef_p99 0.01"'), "no engine failure"),
                        (LIMIT.replace('"signal SIGSEGV"', '"cv2.error"'), "no engine failure"),
                        (LIMIT.replace('"op:DEQUANTIZE"', '"int8"'), "feature")]:
        bad.write_text(text)
        with pytest.raises(BadInput, match=match):
            load_known_limits(bad)
    assert all(lim["error"] and lim["feature"] for lim in load_known_limits())    # the shipped file loads


def test_quick_runs_a_known_limited_row_and_flags_a_limit_that_no_longer_reproduces(tmp_path):
    from harness.gate.known_limits import file_features
    from harness.timing.bench import run_bench
    from quantization.export import export_all
    art = tmp_path / "art"
    export_all(art, [MODEL], variants="onnx.fp32", progress=False)
    feature = sorted(f for f in file_features(next(art.rglob("*.onnx")), "onnx") if f.startswith("op:"))[0]
    lim = tmp_path / "limits.toml"
    lim.write_text(f'[[limit]]\nbackend = "onnxruntime"\nversion = "*"\nvariants = ["*.onnx.fp32"]\n'
                   f'feature = "{feature}"\nerror = "signal SIGSEGV"\nwhy = "a limit this engine no longer has"\n')
    kw = dict(backends=["onnxruntime"], threads=(1,), progress=False, n_eval=8, known_limits=lim)
    (quick,) = run_bench(art, quick=True, **kw)["rows"]
    assert quick["status"] == "ok" and quick["known_limit_fixed"] == "a limit this engine no longer has"


def test_every_repeat_gives_the_same_number_of_timed_runs():
    from harness.timing.rows import merge_latency
    fast = {"latency": {"times_ms": [1.0] * 90, "p50_ms": 1.0, "mean_ms": 1.0}, "load_ms": 1, "loadavg_before": 0,
            "loadavg_after": 0}
    slow = {"latency": {"times_ms": [3.0] * 30, "p50_ms": 3.0, "mean_ms": 3.0}, "load_ms": 1, "loadavg_before": 0,
            "loadavg_after": 0}
    row: dict = {}
    merge_latency(row, [fast, slow, fast])
    assert row["runs_per_repeat"] == 30 and row["n_runs"] == 90
    assert row["mean_ms"] == pytest.approx(5.0 / 3)                # pooled all: (180 + 90) / 210 = 1.29


@pytest.fixture(scope="module")
def other_checkpoint(tmp_path_factory):
    from models.registry import get_model
    d = tmp_path_factory.mktemp("ckpt")
    with torch.random.fork_rng():
        torch.manual_seed(123)                                 # not the tiny model's own seeded weights
        state = get_model(MODEL).build().state_dict()
        state = {k: v + 0.05 * torch.randn_like(v) if v.is_floating_point() else v for k, v in state.items()}
    torch.save({"model": state}, d / "other.pt")
    return d / "other.pt"


def test_export_checkpoint_then_validate_uses_that_checkpoint_as_reference(other_checkpoint, tmp_path):
    from quantization.export import export_all
    art = tmp_path / "art"
    m = export_all(art, [MODEL], checkpoint=other_checkpoint, variants="onnx.fp32,tflite.fp32", progress=False)
    assert m["variants"][0]["source_checkpoint"] == str(other_checkpoint.resolve())
    res = validate_dir(art, n=8, backends=["onnxruntime", "litert"])
    assert res["passed"], [e["reason"] for e in res["variants"]]
    assert all("other.pt" in e["reference"] for e in res["variants"])
    moved = tmp_path / "moved.pt"
    shutil.move(other_checkpoint, moved)
    with pytest.raises(BadInput, match=r"exported from a checkpoint with sha256 .* is missing.*--checkpoint"):
        validate_dir(art, n=8, backends=["onnxruntime"])
    assert validate_dir(art, n=8, backends=["onnxruntime"], checkpoint=moved)["passed"]
    wrong = tmp_path / "wrong.pt"
    torch.save({"model": {}}, wrong)
    with pytest.raises(BadInput, match=r"--checkpoint .*wrong.pt has sha256"):
        validate_dir(art, n=8, backends=["onnxruntime"], checkpoint=wrong)
    shutil.move(moved, other_checkpoint)


def test_one_checkpoint_is_one_reference_wherever_its_path_was_recorded(other_checkpoint, tmp_path):
    # a manifest whose variants were exported from two checkouts records two paths of one checkpoint: one
    # reference run, not two runs of the same name racing for the same output files
    from harness.gate.accuracy import Artifact, Models, reference_key
    from quantization.manifest import sha256_file
    copy = tmp_path / "elsewhere.pt"
    shutil.copy(other_checkpoint, copy)
    sha = sha256_file(other_checkpoint)
    a, b = (Artifact(name=f"{MODEL}.onnx.{p}", model=MODEL, format="onnx", precision=p, path="x.onnx",
                     checkpoint_sha256=sha, checkpoint=str(c)) for p, c in (("fp32", other_checkpoint), ("fp16", copy)))
    models = Models()
    assert reference_key(a, models) == reference_key(b, models)


def test_sensitivity_table_one_layer_in_float(capsys):
    from harness.cli import main
    from harness.gate.sensitivity import sensitivity, sensitivity_table
    res = sensitivity(MODEL, "int8-static", "float-one", n=8, calib_n=16, layers=["/embed_points/Conv"])
    assert [r["layer"] for r in res["rows"]] == ["(all layers quantized)", "(fp32 file)", "/embed_points/Conv"]
    assert res["rows"][1]["metrics"]["coef_p99"] == 0 and res["rows"][0]["metrics"]["coef_p99"] > 0
    table = sensitivity_table(res)
    assert "| /embed_points/Conv | Conv |" in table and "coef_p99" in table and "rot_p99_deg" in table
    assert main(["sensitivity", MODEL, "--layers", "/nope", "--n", "4", "--calib-n", "8"]) == 2
    assert "no such node /nope" in capsys.readouterr().err


def test_float_layers_config_keeps_the_first_convolutions_float():
    from quantization.float_layers import float_first
    assert float_first("blendshapes", "int8-static-mixed") == 12 and float_first("blendshapes", "int8-dynamic") == 2
    assert float_first("blendshapes", "int8-static") == 0          # int8-static is the fully quantized file
    assert float_first("landmarks", "int8-static") == 0 and float_first(MODEL, "int8-dynamic") == 0


def test_a_slow_engine_validates_on_its_own_fewer_samples_and_bench_reuses_them(tmp_path, monkeypatch):
    from harness.backends.onnxruntime_backend import OnnxRuntimeBackend
    from harness.timing.bench import run_bench
    from quantization.export import export_all
    art = tmp_path / "art"
    export_all(art, [MODEL], variants="onnx.fp32", progress=False)
    monkeypatch.setattr(OnnxRuntimeBackend, "eval_n", 4, raising=False)
    res = validate_dir(art, n=8, backends=["onnxruntime"])
    (e,) = res["variants"]
    assert res["passed"] and e["n"] == 4
    rows = run_bench(art, backends=["onnxruntime"], threads=(1,), quick=True, progress=False, n_eval=8)["rows"]
    (row,) = [r for r in rows if r["variant"].endswith("onnx.fp32")]
    assert row["status"] == "ok" and row["accuracy_note"].startswith("outputs from validate's worker")
