"""Per-op profiles (harness/backends/op_profile.py), the bench's work plan (harness/timing/plan.py) and the report
sections on where the time goes."""
from __future__ import annotations

import io

import numpy as np
import pytest

from harness.timing.plan import latency_config
from harness.backends.op_profile import profile_summary
from harness.progress import Steps
from harness.report.sections import op_profile_tables, time_tables


def test_summarize_sums_by_type():
    p = profile_summary("m", [{"name": "a", "type": "CONV_2D", "ms": 1.0}, {"name": "b", "type": "PAD", "ms": 0.25},
                        {"name": "c", "type": "CONV_2D", "ms": 0.5}], "wall")
    assert p["total_ms"] == 1.75 and p["by_type"] == {"CONV_2D": 1.5, "PAD": 0.25}
    assert list(p["by_type"]) == ["CONV_2D", "PAD"]            # slowest type first


def test_tflite_prefix_profile_sums_to_the_model(tmp_path):
    pytest.importorskip("ai_edge_litert")
    import torch
    from ai_edge_litert.interpreter import Interpreter

    from harness.backends.op_profile import tflite_prefix_profile
    from quantization.export_tflite import _Named
    import litert_torch

    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=2, padding=1), torch.nn.ReLU(),
                              torch.nn.Conv2d(8, 4, 1)).eval()
    edge = litert_torch.convert(_Named(net, ["x"], ["y"]).eval(), sample_kwargs={"x": torch.rand(1, 3, 32, 32)})
    path = tmp_path / "m.tflite"
    path.write_bytes(bytes(edge.model_content()))
    x = np.random.default_rng(0).random((1, 3, 32, 32), dtype=np.float32)

    def set_inputs(it):
        it.set_tensor(it.get_input_details()[0]["index"], x)
    prof = tflite_prefix_profile(path, Interpreter, 1, set_inputs, budget_s=0.2)
    assert prof["unit_ms"] == "thread CPU" and len(prof["ops"]) >= 2
    assert "CONV_2D" in prof["by_type"] and prof["total_ms"] > 0
    assert abs(sum(o["ms"] for o in prof["ops"]) - prof["total_ms"]) < 1e-3


def test_latency_config_bounds_slow_engines_and_bare_once():
    class Slow:
        latency_protocol = {"min_runs": 10, "max_s": 1.5}
    cfg = {"min_runs": 50, "max_s": 5.0, "min_s": 0.5}
    assert latency_config(cfg, Slow(), None, 0) == {"min_runs": 10, "max_s": 1.5, "min_s": 0.5, "bare": True}
    assert latency_config(cfg, Slow(), None, 2)["bare"] is False
    assert latency_config(cfg, Slow(), None, 0, first_threads=False)["bare"] is False
    assert latency_config(cfg, Slow(), {"min_runs": 5}, 1)["min_runs"] == 50     # a caller's protocol wins
    assert latency_config(cfg, object(), None, 1)["min_runs"] == 50


def test_progress_lines_in_a_log():
    buf = io.StringIO()
    with Steps(True, 2, "bench", stream=buf) as step:
        step("a x t=1")
        step("b y t=2")
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("[") and "bench 1/2" in lines[0] and lines[1].endswith("b y t=2")


def test_report_sections():
    prof = profile_summary("m", [{"name": "0:CONV_2D", "type": "CONV_2D", "ms": 1.0}], "thread CPU")
    prof8 = profile_summary("m", [{"name": "0:CONV_2D", "type": "CONV_2D[int8]", "ms": 0.5},
                            {"name": "1:PAD", "type": "PAD", "ms": 0.0},
                            {"name": "2:CONV_2D", "type": "CONV_2D[int8]", "ms": 0.25, "fused": "1:PAD [1, 4]"}],
                       "thread CPU")
    rows = [{"model": "m", "variant": "m.tflite.fp32", "format": "tflite", "precision": "fp32", "backend": "litert",
             "threads": 1, "status": "ok", "bench_s": 3.0, "op_profile": prof, "n_runs": 50, "p50_ms": 1.0},
            {"model": "m", "variant": "m.tflite.int8-static", "format": "tflite", "precision": "int8-static",
             "backend": "litert", "threads": 1, "status": "ok", "bench_s": 1.0, "op_profile": prof8}]
    rep = {"rows": rows, "timing": {"accuracy_s": 2.0}}
    times = {t: body for t, _h, body, _n in time_tables(rep)}
    assert times["Bench time per backend"][0][:2] == ["litert", "4.0"]
    tables = {t: (h, body) for t, h, body, _n in op_profile_tables(rep)}
    head, body = tables["Per-op profile: m tflite on litert"]
    assert head == ["op type", "fp32", "int8-static"]
    assert body[-1] == ["total", "1.000", "0.750"]
    top = tables["Top ops: m tflite on litert"][1]
    assert any("fused PAD" in r[1] for r in top)


def test_export_reuses_an_artifact_built_from_the_same_inputs(tmp_path):
    from quantization.export import export_all
    from quantization.manifest import load_manifest
    first = export_all(tmp_path, ["blendshapes"], variants="onnx.fp32", progress=False, reuse=True)
    assert first["reused"] == [] and first["variants"][0]["build_key"]
    again = export_all(tmp_path, ["blendshapes"], variants="onnx.fp32", progress=False, reuse=True)
    assert again["reused"] == ["blendshapes.onnx.fp32"] and again["variants"] == first["variants"]
    (tmp_path / first["variants"][0]["path"]).write_bytes(b"changed")       # a file that no longer matches
    third = export_all(tmp_path, ["blendshapes"], variants="onnx.fp32", progress=False, reuse=True)
    assert third["reused"] == [] and load_manifest(tmp_path)["variants"][0]["sha256"] == first["variants"][0]["sha256"]


def test_op_profiles_are_kept_beside_the_manifest_for_a_week_per_file_and_runtime(tmp_path):
    from types import SimpleNamespace

    from harness.timing.plan import PROFILE_MAX_AGE_DAYS, cached_op_profile, load_op_profiles, store_op_profiles

    class B:
        name = "onnxruntime"

        def __init__(self, version="1.0"):
            self._v = version

        def version(self):
            return self._v

    v = SimpleNamespace(sha256="ab" * 32, path="x.onnx")
    prof = {"ops": [{"name": "conv", "type": "Conv", "ms": 1.0}], "total_ms": 1.0, "measured_unix": 1000.0}
    store_op_profiles(tmp_path, [(v, B(), 1, prof), (v, B(), 2, {"error": "no profile"})])
    kept = load_op_profiles(tmp_path)
    assert cached_op_profile(kept, v, B(), 1, now=1000.0 + 3600) == prof
    assert cached_op_profile(kept, v, B(), 2, now=1000.0) is None              # errors are not kept
    assert cached_op_profile(kept, v, B("1.1"), 1, now=1000.0) is None         # another runtime version
    assert cached_op_profile(kept, SimpleNamespace(sha256="cd" * 32, path="x.onnx"), B(), 1, now=1000.0) is None
    assert cached_op_profile(kept, v, B(), 1, now=1000.0 + PROFILE_MAX_AGE_DAYS * 86400 + 1) is None

    class K(B):                     # the same runtime version running other kernels (LiteRT: AMX denied or not)
        def kernels(self):
            return "xnnpack-vnni"
    assert cached_op_profile(kept, v, K(), 1, now=1000.0) is None


def test_a_pass_times_one_thread_rows_two_at_a_time_on_two_cores_and_the_first_thread_count_first(monkeypatch):
    from harness.timing.plan import pass_plan
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    from harness.gate.row_checks import RowJob
    todo = [RowJob({"threads": t}, f"v{i}", "b", 8) for i in range(3) for t in (1, 2)]
    plan = pass_plan(todo, [1, 2])
    assert [(slots, [c.row["threads"] for c in rows]) for slots, rows in plan] == [(2, [1, 1, 1]), (1, [2, 2, 2])]
    assert [c.v for c in plan[0][1]] == ["v0", "v1", "v2"]
    assert [slots for slots, _ in pass_plan(todo, [1, 2], at_once=False)] == [1, 1]
    assert [rows[0].row["threads"] for _, rows in pass_plan(todo, [2, 1])] == [2, 1]
