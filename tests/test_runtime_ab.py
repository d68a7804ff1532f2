"""Runtime upgrade A/B: the side-venv backends of the previous onnxruntime and ai-edge-litert releases load and
run a tiny file (and give the current release's numbers on it), ``runtime_ab`` pairs every variant's latency per
pass and scores both runtimes on the same samples, and its verdict rule reads an interval as written.

The venvs are built by ``blendbench setup-runtimes`` (scripts/install.sh runs it; under CI a failure there fails
the install). Off CI a test that needs one skips, naming the command; under CI a missing venv fails.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from harness.backends import BACKENDS
from harness.backends.litert_previous import LiteRTPreviousBackend
from harness.backends.onnxruntime_previous import OnnxRuntimePreviousBackend
from harness.runtimes import lock_pins
from harness.upgrades.runtime_ab import paired_latency, resolve_runtime, runtime_ab, sample_errors
from models.errors import BadInput

MODEL = "blendshapes-tiny"
PREVIOUS = [OnnxRuntimePreviousBackend, LiteRTPreviousBackend]


def _need(cls) -> None:
    ok, why = cls().available()
    if not ok:
        assert os.environ.get("CI") != "true", f"under CI the promised side venv must be set up: {why}"
        pytest.skip(why)


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    """The tiny model's ONNX fp32 file: (folder, its variant). ONNX only: a TFLite export costs minutes on the
    loaded 2-core machine; LiteRT's previous release runs MediaPipe's blendshape file instead."""
    from harness.gate.accuracy import manifest_variants
    from quantization.export import export_all
    from quantization.manifest import load_manifest
    out = tmp_path_factory.mktemp("art")
    export_all(out, [MODEL], calib_n=8, variants="onnx.fp32", progress=False)
    (v,) = manifest_variants(load_manifest(out), out)
    return out, v


def _mediapipe_blendshapes():
    """MediaPipe's released blendshape file as imported beside the cache (``setup-runtimes`` fetches it, as it
    builds the side venvs); None where it is not fetched."""
    from harness.gate.accuracy import manifest_variants
    from harness.imports.baselines import NAMES, cache_dir
    from quantization.manifest import load_manifest
    folder = cache_dir() / "mediapipe"
    if not (folder / "manifest.json").is_file():
        return None, None
    vs = {v.name: v for v in manifest_variants(load_manifest(folder), folder)}
    return vs.get(NAMES["blendshapes"]), "blendshapes"


def _file_for(cls, artifacts):
    """(variant, the task whose held-out inputs it takes) for the previous release of ``cls``'s runtime."""
    if cls.formats[0] == "onnx":
        return artifacts[1], MODEL
    v, task = _mediapipe_blendshapes()
    if v is None:
        assert os.environ.get("CI") != "true", "under CI setup-runtimes fetches MediaPipe's files"
        pytest.skip("MediaPipe's blendshape file not fetched (run blendbench setup-runtimes)")
    return v, task


@pytest.mark.parametrize("cls", PREVIOUS, ids=lambda c: c.name)
def test_previous_release_runs_a_file_in_its_venv(cls, artifacts, tmp_path):
    from harness.gate.accuracy import Models, eval_sets, measure, write_eval_npz
    _need(cls)
    v, task = _file_for(cls, artifacts)
    npz = write_eval_npz(eval_sets(Models().spec(task), 4, 3), tmp_path, task)
    old_res, old = measure(v, cls(), npz, tmp_path, timeout=120)
    new_res, new = measure(v, BACKENDS[cls.current](), npz, tmp_path, timeout=120)
    assert old_res["status"] == "ok", old_res.get("reason")
    # the worker ran the venv's release, not the main environment's
    want = cls.env.requirements[-1].split("==")[1]
    assert old_res["version"] == want == cls().version() != new_res["version"]
    for s in old:
        for k in old[s]:
            assert old[s][k].shape == new[s][k].shape
            np.testing.assert_allclose(old[s][k], new[s][k], atol=1e-4)


def test_runtime_ab_pairs_latency_and_scores_both_on_the_same_samples(artifacts):
    _need(OnnxRuntimePreviousBackend)
    doc = runtime_ab(artifacts[0], "onnxruntime==1.31.1", threads=(1,), repeats=2, n=4, progress=False,
                     max_rounds=1)
    assert doc["runtime"]["old"] == "1.31.1" and doc["runtime"]["new"] == BACKENDS["onnxruntime"]().version()
    (lat,) = doc["latency"]
    assert lat["variant"].endswith("onnx.fp32") and lat["repeats"] == 2
    assert lat["lo"] <= lat["ratio"] <= lat["hi"] and lat["verdict"] in ("SAME", "SLOWER", "FASTER", "UNKNOWN")
    (acc,) = doc["accuracy"].values()
    assert {o["output"] for o in acc["outputs"]} == {"blendshapes", "rotation6d"}
    for o in acc["outputs"]:
        assert o["samples"] == 8 and np.isfinite(o["old"]) and np.isfinite(o["max_abs_old_new"])
        assert o["identical"] == (o["max_abs_old_new"] == 0.0)


def _row(ms, status="ok"):
    return {"status": status, "repeat_p10_ms": list(ms), "reason": "" if status == "ok" else "crashed"}


def test_verdict_rule_reads_the_paired_interval():
    drift = [1.0, 1.3, 0.9, 1.1, 1.2]          # the machine's drift from pass to pass: cancels in the pairs
    slower = paired_latency(_row(drift), _row([1.10 * x for x in drift]), "p10")
    assert slower["verdict"] == "SLOWER" and abs(slower["ratio"] - 1.10) < 1e-9
    assert paired_latency(_row(drift), _row([0.8 * x for x in drift]), "p10")["verdict"] == "FASTER"
    same = paired_latency(_row(drift), _row([x * (1 + e) for x, e in zip(drift, [.01, -.01, .0, .005, -.005])]),
                          "p10")
    assert same["verdict"] == "SAME"
    wide = paired_latency(_row(drift), _row([x * (1 + e) for x, e in zip(drift, [.2, -.15, .1, -.1, .05])]),
                          "p10")
    assert wide["verdict"] == "UNKNOWN" and wide["lo"] < 1 / 1.03 < 1.03 < wide["hi"]
    assert paired_latency(_row([1.0]), _row([2.0]), "p10")["verdict"] == "UNKNOWN"
    crashed = paired_latency(_row(drift), _row([], "failed"), "p10")
    assert crashed["verdict"] == "UNKNOWN" and crashed["why"].startswith("not timed: new: failed")


def test_sample_errors_are_in_each_outputs_units():
    ref = np.zeros((2, 4, 2))
    out = ref.copy()
    out[0, :, 0] = 3.0                      # every point of sample 0 moved 3 px
    assert sample_errors("points", ref, out).tolist() == [3.0, 0.0]
    coef = np.zeros((2, 52))
    assert sample_errors("coefficients", coef, coef + np.eye(2, 52) * 0.5).tolist() == [0.5, 0.5]
    r6 = np.array([[1.0, 0, 0, 0, 1, 0]] * 2)
    assert np.allclose(sample_errors("rotation6d", r6, r6), 0.0, atol=1e-6)


def test_runtime_spellings_and_pins():
    assert resolve_runtime("onnxruntime==1.31.1") is OnnxRuntimePreviousBackend
    assert resolve_runtime("litert==2.2.0") is resolve_runtime("ai-edge-litert==2.2.0") is LiteRTPreviousBackend
    for bad in ("onnxruntime==0.1", "onnxruntime", "tensorflow==2.0"):
        with pytest.raises(BadInput, match="known: onnxruntime==1.31.1, ai-edge-litert==2.2.0"):
            resolve_runtime(bad)
    numpy_pin, = lock_pins("numpy")
    assert numpy_pin == f"numpy=={np.__version__}"      # the side venvs get the main environment's numpy
    assert OnnxRuntimePreviousBackend.env.requirements[0] == numpy_pin


def test_cli_bad_runtime_is_one_line(tmp_path):
    (tmp_path / "manifest.json").write_text("{}")
    p = subprocess.run([sys.executable, "-m", "harness.cli", "compare", "--runtime", "onnxruntime==0.1",
                        str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0
    assert p.stderr.startswith("error: --runtime 'onnxruntime==0.1': no side environment")


class _Env:
    """A side venv that is not set up yet; ``setup`` says what it does, or fails like pip."""
    name, requirements = "onnxruntime-9.9", ("onnxruntime==9.9",)

    def __init__(self, fails: bool):
        self.fails, self.built = fails, False

    def ready(self) -> bool:
        return self.built

    def setup(self, log=print) -> bool:
        if self.fails:
            raise RuntimeError("pip install exited 1")
        log(f"{self.name}: ready")
        self.built = True
        return True


def test_first_use_builds_the_venv_and_says_so():
    from harness.upgrades.runtime_ab import ensure_env
    said = []
    cls = type("Old", (), {"env": _Env(fails=False)})
    ensure_env(cls, said.append)
    assert said[0].startswith("onnxruntime-9.9: not set up yet: building it now") and said[-1].endswith("ready")
    ensure_env(cls, said.append)            # in place: nothing more to say
    assert len(said) == 2
    with pytest.raises(BadInput, match="onnxruntime-9.9: setup failed: pip install exited 1"):
        ensure_env(type("Old", (), {"env": _Env(fails=True)}), said.append)


def test_unknown_rows_get_more_rounds_within_the_budget(tmp_path, monkeypatch):
    """A row UNKNOWN after its first run gets another bench run of its file; the passes of both runs are pairs."""
    import hashlib
    import json
    from pathlib import Path
    from types import SimpleNamespace
    import harness.timing.bench
    from harness.upgrades import runtime_ab as ab
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "f.onnx").write_bytes(b"x")
    (tmp_path / "manifest.json").write_text(json.dumps({"schema": 1, "variants": [
        {"name": "m.onnx.fp32", "model": "m", "format": "onnx", "precision": "fp32", "path": "m/f.onnx",
         "sha256": hashlib.sha256(b"x").hexdigest(), "bytes": 1, "op_counts": {}, "converter": {}, "source_checkpoint_sha256": None,
         "calibration": None, "inputs": [], "outputs": []}]}))
    old, new = SimpleNamespace(name="old"), SimpleNamespace(name="new")
    v = SimpleNamespace(name="m.onnx.fp32", model="m", precision="fp32")
    drift = [1.0, 1.3, 0.9]

    def rows(ratios):
        return [{"variant": v.name, "backend": b.name, "threads": 1, "status": "ok",
                 "repeat_p10_ms": [d * (r if b is new else 1.0) for d, r in zip(drift, ratios)]} for b in (old, new)]
    first = rows([1.02, 1.20, 1.14])                    # mean +12 %, too spread over 3 passes: UNKNOWN
    calls = []
    import quantization.manifest as qm              # the stand-in file is no ONNX model: manifests read / written as JSON
    monkeypatch.setattr(qm, "load_manifest", lambda folder: json.loads((Path(folder) / "manifest.json").read_text()))
    monkeypatch.setattr(qm, "write_manifest", lambda folder, m: (Path(folder) / "manifest.json").write_text(json.dumps(m)))
    monkeypatch.setattr(harness.timing.bench, "run_bench",
                        lambda folder, **kw: calls.append(sorted(p.name for p in Path(folder).iterdir()))
                        or {"rows": rows([1.11, 1.12, 1.13])})
    pairs = {(v.name, 1): ab._row_pair(first, v.name, 1, old, new)}
    lat = ab._judge_all([v], (1,), pairs, "p10", ab.MARGIN)
    assert lat[0]["verdict"] == "UNKNOWN"
    said = []
    rounds = ab._more_rounds(tmp_path, [v], lat, pairs, (old, new), "p10", ab.MARGIN, {}, first_s=10.0,
                             max_rounds=3, budget_s=15.0, log=said.append)
    # one more round fits in 15 s (each ~10 s); the second more would not, and the row was decided anyway
    assert calls == [["m", "manifest.json"]] and rounds == {(v.name, 1): 2}
    (x,) = ab._judge_all([v], (1,), pairs, "p10", ab.MARGIN, rounds)
    assert x["repeats"] == 6 and x["verdict"] == "SLOWER" and x["rounds"] == 2
    assert said[0].startswith("runtime A/B: round 2 of at most 3 for 1 UNKNOWN rows")
    # no budget: the row stays UNKNOWN and the log says why
    pairs = {(v.name, 1): ab._row_pair(first, v.name, 1, old, new)}
    assert ab._more_rounds(tmp_path, [v], lat, pairs, (old, new), "p10", ab.MARGIN, {}, first_s=10.0,
                           max_rounds=3, budget_s=5.0, log=said.append) == {(v.name, 1): 1}
    assert "stay UNKNOWN" in said[-1] and len(calls) == 1
