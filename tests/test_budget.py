"""Frame budget: device profiles, pipeline p90 -> PASS/FAIL with headroom."""
from __future__ import annotations

import pytest

from harness.stages import stage_matches
from harness.timing.budget import DeviceProfile, budget_entries, device_profile, pipelines
from harness.pipeline import measure_pre_post_ms
from models.errors import BadInput


def row(model, variant, backend, threads, p90, status="ok", fmt="onnx", precision="fp32"):
    return {"model": model, "variant": variant, "format": fmt, "precision": precision, "backend": backend,
            "threads": threads, "status": status, "reason": "" if status == "ok" else "skipped: x",
            "p50_ms": None if p90 is None else p90 * 0.8, "p90_ms": p90}


def test_default_profile_is_this_machine_at_30_fps():
    p = device_profile()
    assert p.name == "this-machine"
    assert p.budget_ms == pytest.approx(33.3)
    assert p.fps_target == 30
    assert pipelines()["blendshapes"] == ["task:blendshapes"]


def test_unknown_profile_and_bad_config_are_bad_input(tmp_path):
    with pytest.raises(BadInput, match="unknown device profile 'nope'"):
        device_profile("nope")
    bad = tmp_path / "d.toml"
    bad.write_text("[profiles.x]\nbudget_ms = -1\n")
    with pytest.raises(BadInput, match="budget_ms must be > 0"):
        device_profile("x", bad)
    bad.write_text("this is = not toml [")
    with pytest.raises(BadInput, match="not valid TOML"):
        device_profile(None, bad)


def test_pass_fail_headroom_and_fps():
    prof = DeviceProfile("dev", 10.0, 100.0)
    rows = [row("blendshapes", "blendshapes.onnx.fp32", "onnxruntime", 1, 4.0),
            row("blendshapes", "blendshapes.onnx.fp32", "onnxruntime", 2, 12.0),
            row("blendshapes", "blendshapes.tflite.fp32", "litert", 1, None, status="skipped", fmt="tflite")]
    out = budget_entries(rows, prof, {"blendshapes": 1.0}, {"blendshapes": ["blendshapes"]})
    assert len(out) == 2                                   # the skipped row has no entry
    by_t = {e["threads"]: e for e in out}
    e1 = by_t[1]
    assert e1["p90_ms"] == pytest.approx(5.0) and e1["pre_post_ms"] == 1.0
    assert e1["headroom_ms"] == pytest.approx(5.0) and e1["fps"] == pytest.approx(200.0)
    assert e1["headroom_fps"] == pytest.approx(100.0) and e1["passed"] is True
    assert {"pipeline", "backend", "variant", "threads", "p90_ms", "budget_ms", "headroom_ms", "fps",
            "passed"} <= set(e1)
    assert by_t[2]["passed"] is False and by_t[2]["headroom_ms"] == pytest.approx(-3.0)


def test_full_pipeline_needs_every_stage_of_the_same_kind():
    prof = DeviceProfile("dev", 33.3, 30.0)
    defs = {"blendshapes": ["blendshapes"], "full": ["landmarks", "blendshapes"]}
    rows = [row("blendshapes", "blendshapes.onnx.fp32", "onnxruntime", 1, 2.0),
            row("blendshapes", "blendshapes.onnx.int8-dynamic", "onnxruntime", 1, 1.0, precision="int8-dynamic")]
    assert {e["pipeline"] for e in budget_entries(rows, prof, {}, defs)} == {"blendshapes"}
    rows.append(row("landmarks", "landmarks.onnx.fp32", "onnxruntime", 1, 20.0))
    full = [e for e in budget_entries(rows, prof, {"full": 0.5}, defs) if e["pipeline"] == "full"]
    assert len(full) == 1                                  # no int8 landmark model: no int8 full pipeline
    assert full[0]["p90_ms"] == pytest.approx(22.5)
    assert full[0]["stages"] == {"landmarks": 20.0, "blendshapes": 2.0}
    assert full[0]["variant"] == "full.onnx.fp32" and full[0]["passed"]


def test_pre_post_processing_is_measured():
    try:
        m = measure_pre_post_ms("landmarks", n=50)
    except FileNotFoundError as e:
        pytest.skip(f"MediaPipe topology data missing: {e}")
    assert 0 < m["p50_ms"] <= m["p90_ms"] < 5.0 and m["n"] == 50


def test_nightly_budget_adds_image_pre_processing_to_the_full_pipeline():
    from harness.nightly import budget_step
    rows = [row("landmarks", "landmarks.tflite.fp32", "litert", 1, 5.0),
            row("blendshapes", "blendshapes.tflite.fp32", "litert", 1, 0.5)]
    for r in rows:
        r["format"], r["precision"] = "tflite", "fp32"
    entries, meta = budget_step(rows, None)
    by = {e["pipeline"]: e for e in entries}
    assert set(by) == {"blendshapes", "full", "video"}
    assert meta["pre_post"]["full"]["frame"] == [640, 480]          # crop + scale of a camera frame
    assert by["full"]["pre_post_ms"] == pytest.approx(meta["pre_post"]["full"]["p90_ms"], abs=1e-3)
    assert by["full"]["p90_ms"] == pytest.approx(5.5 + by["full"]["pre_post_ms"], abs=1e-3)
    video = meta["pre_post"]["video"]                                # + the temporal filter per frame
    assert 0 < video["filter_p90_ms"] < 5.0 and by["video"]["variant"] == "video.tflite.fp32"
    assert by["video"]["pre_post_ms"] == pytest.approx(video["p90_ms"], abs=1e-3)


def test_a_stage_names_a_registered_model_exactly_or_a_task():
    prof = DeviceProfile("dev", 33.3, 30.0)
    rows = [row(m, f"{m}.onnx.fp32", "onnxruntime", 1, 0.1 * (i + 1))
            for i, m in enumerate(["blendshapes", "blendshapes-tiny", "blendshapes-other", "blendshapesx",
                                   "landmarks-tiny"])]
    out = budget_entries(rows, prof, {}, {"blendshapes": ["blendshapes"]})
    assert [e["variant"] for e in out] == ["blendshapes.onnx.fp32"]      # not the tests' tiny model, not a prefix
    out = budget_entries(rows, prof, {}, {"any": ["task:blendshapes"]})
    assert sorted(e["variant"] for e in out) == ["blendshapes-tiny.onnx.fp32", "blendshapes.onnx.fp32"]
    assert stage_matches("blendshapes-tiny", "blendshapes-tiny") and not stage_matches("blendshapes", "blendshapes-tiny")
    assert not stage_matches("task:blendshapes", "blendshapes-other")    # not registered: no task
    assert stage_matches("task:landmarks", "landmarks-tiny") and not stage_matches("task:landmarks", "blendshapes")


def test_picture_pipeline_counts_what_run_runs_on_a_picture():
    """The picture row: the detector twice (view, mirror), landmarks three times (the box crop, the tracked crop mirrored)."""
    from harness.stages import stage_runs
    assert pipelines()["picture"] == ["task:detector*2", "task:landmarks*3", "task:blendshapes"]
    assert stage_runs("task:landmarks*4") == ("task:landmarks", 4) and stage_runs("task:blendshapes") == \
        ("task:blendshapes", 1)
    with pytest.raises(ValueError, match="whole number"):
        stage_runs("task:landmarks*x")
    prof = DeviceProfile("dev", 33.3, 30.0)
    rows = [row("detector", "detector.tflite.fp32", "litert", 1, 1.0, fmt="tflite"),
            row("landmarks", "landmarks.tflite.fp32", "litert", 1, 3.0, fmt="tflite"),
            row("blendshapes", "blendshapes.tflite.fp32", "litert", 1, 0.5, fmt="tflite")]
    (pic,) = [e for e in budget_entries(rows, prof, {"picture": 0.25}) if e["pipeline"] == "picture"]
    assert pic["runs"] == {"detector": 2, "landmarks": 3, "blendshapes": 1}
    assert pic["p90_ms"] == pytest.approx(2 * 1.0 + 3 * 3.0 + 0.5 + 0.25)
    (vid,) = [e for e in budget_entries(rows, prof) if e["pipeline"] == "video"]
    assert vid["runs"] == {"landmarks": 1, "blendshapes": 1} and vid["p90_ms"] == pytest.approx(3.5)
