"""Backends, worker and latency protocol on the tiny registered model.

Every backend agrees with torch fp32; a crash, a hang, a corrupt artifact and
a missing backend each become a row with the reason while the run goes on.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harness.gate.accuracy import Models, evaluate_variants, manifest_variants
from harness.backends import BACKENDS, backends_for, resolve_backend
from harness.backends._tflite import _Tensor
from harness.timing.bench import run_bench
from harness.timing.rows import ROW_KEYS
from harness.workers.runner import run_worker
from harness.workers.worker import latency_stats

MODEL = "blendshapes-tiny"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("art")
    export_all(out, [MODEL], calib_n=8, variants="onnx.fp32,tflite.fp32", progress=False)
    return out


def _variant(artifacts, fmt):
    from quantization.manifest import load_manifest
    return next(v for v in manifest_variants(load_manifest(artifacts), artifacts) if v.format == fmt)


def test_every_backend_agrees_with_torch(artifacts, tmp_path):
    from quantization.manifest import load_manifest
    names = ["onnxruntime", "litert", "tflite-runtime"]
    rows = evaluate_variants(manifest_variants(load_manifest(artifacts), artifacts), names, Models(), n=8, seed=3,
                    workdir=tmp_path, timeout=120, include_reference=True)
    got = {(r["format"], r["backend"]): r for r in rows}
    assert set(got) == {("torch", "torch"), ("onnx", "onnxruntime"), ("tflite", "litert"),
                        ("tflite", "tflite-runtime")}
    assert got[("torch", "torch")]["metrics"]["max_abs"] == 0.0
    for key, r in got.items():
        if r["status"] == "skipped":
            assert key[1] == "tflite-runtime" and "setup-runtimes" in r["reason"]
            continue
        assert r["status"] == "ok", r["reason"]
        m = r["metrics"]
        assert m["max_abs"] < 1e-5 and m["cosine_min"] > 0.99999, (key, m)
        assert abs(m["dmne"]) < 1e-3 and abs(m["dmne_noisy"]) < 1e-3


def test_latency_protocol_and_bare_loop(artifacts, tmp_path):
    v = _variant(artifacts, "onnx")
    np.savez(tmp_path / "feed.npz", landmarks=np.full((1, 146, 2), 200.0, np.float32) +
             np.random.default_rng(0).normal(size=(1, 146, 2)).astype(np.float32) * 30)
    cfg = {"feed": str(tmp_path / "feed.npz"), "warmup_runs": 3, "warmup_s": 0.0, "min_runs": 40,
           "min_s": 0.05, "block": 10, "bare": True}
    res = run_worker(BACKENDS["onnxruntime"](), {"artifact": v.path, "threads": 1, "inputs": v.inputs,
                                                 "outputs": v.outputs, "latency": cfg}, timeout=60)
    assert res["status"] == "ok", res["reason"]
    lat = res["latency"]
    assert lat["n_runs"] >= 40 and lat["timed_s"] >= 0.05 and len(lat["times_ms"]) == lat["n_runs"]
    assert lat["min_ms"] <= lat["p50_ms"] <= lat["p90_ms"] <= lat["p99_ms"]
    assert lat["bare"]["n_runs"] == lat["n_runs"] and lat["overhead_pct"] is not None
    assert 0 < res["load_ms"] < 30_000 and 10 < res["peak_rss_mb"] < 2000
    assert res["loadavg_before"] >= 0 and res["loadavg_after"] >= 0


def test_faults_become_rows_and_the_run_goes_on(artifacts, tmp_path):
    broken = tmp_path / "art"
    shutil.copytree(artifacts, broken)
    tfl = _variant(broken, "tflite")
    data = bytearray(Path(tfl.path).read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = bytes(64)          # same size, new content
    Path(tfl.path).write_bytes(bytes(data))
    res = run_bench(broken, backends=["onnxruntime", "litert", "doubles:CrashingBackend",
                                      "doubles:HangingBackend", "doubles:MissingBackend"],
                    threads=(1,), quick=True, accuracy=False, timeout=6, progress=False,
                    protocol={"min_runs": 10, "min_s": 0.02})
    rows = {(r["variant"].split(".", 1)[1], r["backend"]): r for r in res["rows"]}
    assert all(set(ROW_KEYS) <= set(r) for r in res["rows"])
    ok = rows[("onnx.fp32", "onnxruntime")]
    assert ok["status"] == "ok" and ok["p50_ms"] > 0 and ok["n_runs"] >= 10 and ok["bare_p50_ms"] > 0
    crash = rows[("onnx.fp32", "test-crash")]
    assert crash["status"] == "failed" and "SIGSEGV" in crash["reason"]
    hang = rows[("onnx.fp32", "test-hang")]
    assert hang["status"] == "failed" and hang["reason"] == "timeout after 6s"
    missing = rows[("onnx.fp32", "test-missing")]
    assert missing["status"] == "skipped" and missing["reason"].startswith("skipped: ")
    corrupt = rows[("tflite.fp32", "litert")]
    assert corrupt["status"] == "failed" and "tflite_fp32.tflite" in corrupt["reason"] and "sha256" in corrupt["reason"]
    assert res["overhead"]["rows"] and res["versions"]["onnxruntime"]
    assert res["machine"]["cores_logical"] >= 1


def test_unloadable_file_and_bad_feeds_are_failed_results(artifacts, tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x08\x07garbage" * 10)
    ort = BACKENDS["onnxruntime"]()
    res = run_worker(ort, {"artifact": str(junk), "threads": 1}, timeout=60)
    assert res["status"] == "failed" and "junk.onnx: cannot load" in res["reason"]
    v = _variant(artifacts, "onnx")
    bad = {"shape": np.zeros((2, 146, 3), np.float32), "dtype": np.zeros((2, 146, 2), np.float64),
           "nan": np.full((2, 146, 2), np.nan, np.float32)}
    jobs = []
    for k, arr in bad.items():
        np.savez(tmp_path / f"{k}.npz", landmarks=arr)
        jobs.append([str(tmp_path / f"{k}.npz"), str(tmp_path / f"{k}.out.npz")])
    for (src, _), want in zip(jobs, ["has shape (2, 146, 3), model expects (N, 146, 2)",
                                     "has dtype float64, model expects float32", "contains NaN"]):
        res = run_worker(ort, {"artifact": v.path, "inputs": v.inputs, "outputs": v.outputs,
                               "run": [[src, src + ".out.npz"]]}, timeout=60)
        assert res["status"] == "failed" and src in res["reason"] and "'landmarks'" in res["reason"], res
        assert want in res["reason"]


def test_workers_import_no_torch_unless_torch():
    code = ("import sys, harness.workers.worker, harness.backends, harness.workers.runner; "
            "[harness.backends.resolve_backend(n)().available() for n in harness.backends.BACKENDS "
            " if not n.startswith('opencl')]; "
            "print(','.join(m for m in ('torch', 'onnxruntime', 'ai_edge_litert') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_tflite_runtime_backend_names_its_venv_or_skips():
    b = BACKENDS["tflite-runtime"]()
    ok, why = b.available()
    if ok:
        assert b.python and Path(b.python).is_file() and b.version() == "2.14.0"
        probe = subprocess.run([b.python, "-c", "import torch"], capture_output=True)
        assert probe.returncode != 0        # the side venv stays torch-free
    else:
        assert why == "tflite-runtime env not set up (run blendbench setup-runtimes)"
        assert os.environ.get("CI") != "true", f"CI=true: a promised backend is missing: {why}"


def test_quantized_tensor_io_uses_scale_and_zero_point():
    t = _Tensor("x", {"index": 0, "shape": [1, 3], "dtype": np.int8, "quantization": (0.5, -3)})
    q = t.quantize(np.array([[0.0, 40.0, 100.0]], np.float32))
    assert q.dtype == np.int8 and q.tolist() == [[-3, 77, 127]]          # 100 clips at int8 max
    np.testing.assert_allclose(t.dequantize(q), [[0.0, 40.0, 65.0]])
    f = _Tensor("y", {"index": 1, "shape": [1, 3], "dtype": np.float32, "quantization": (0.0, 0)})
    assert f.scale is None and f.dequantize(np.ones(3, np.float32)).dtype == np.float32


def test_latency_stats_and_backend_table():
    s = latency_stats([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s["p50_ms"] == 3.0 and s["min_ms"] == 1.0 and s["n_runs"] == 5 and s["p99_ms"] > s["p90_ms"]
    assert latency_stats([])["n_runs"] == 0
    assert [c.name for c in backends_for("tflite", ["litert", "tflite-runtime", "onnxruntime"])] == \
        ["litert", "tflite-runtime"]
    assert resolve_backend("doubles:CrashingBackend").name == "test-crash"
    with pytest.raises(KeyError):
        resolve_backend("no-such-backend")
    json.dumps(BACKENDS["litert"]().available())


def test_bench_cli_json_and_bad_flags(artifacts, capsys):
    from harness.cli import main
    rc = main(["bench", str(artifacts), "--backend", "onnxruntime", "--threads", "1", "--quick",
               "--no-accuracy", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and [r["backend"] for r in doc["rows"]] == ["onnxruntime"]
    assert doc["rows"][0]["status"] == "ok" and doc["rows"][0]["p90_ms"] > 0
    assert set(doc) >= {"rows", "machine", "versions", "overhead", "protocol"}
    assert main(["bench", str(artifacts), "--backend", "nope"]) == 2
    assert main(["bench", str(artifacts), "--threads", "one"]) == 2
    assert capsys.readouterr().err.count("error: ") == 2


def test_torch_backend_loads_a_registered_model_by_name(tmp_path):
    from models.registry import get_model
    x = get_model(MODEL).eval_set(3, 0, False).inputs["landmarks"]
    np.savez(tmp_path / "x.npz", landmarks=x)
    res = run_worker(BACKENDS["torch"](), {"artifact": MODEL, "threads": 1,
                                           "run": [[str(tmp_path / "x.npz"), str(tmp_path / "y.npz")]]}, timeout=120)
    assert res["status"] == "ok", res["reason"]
    with np.load(tmp_path / "y.npz") as z:
        assert z["blendshapes"].shape == (3, 52) and z["rotation6d"].shape == (3, 6)


def test_bench_without_torch_or_accuracy_needs_no_weights(artifacts):
    """The torch reference (which loads the weights) is built only when torch rows or accuracy are asked for."""
    import dataclasses

    from models.registry import get_model
    spec = dataclasses.replace(get_model(MODEL), weights=Path("/nonexistent/blendshapes.pt"))
    res = run_bench(artifacts, backends=["onnxruntime"], threads=(1,), quick=True, accuracy=False, progress=False,
                    models={MODEL: spec}, protocol={"min_runs": 5, "min_s": 0.01})
    assert [r["status"] for r in res["rows"]] == ["ok"], [r["reason"] for r in res["rows"]]
