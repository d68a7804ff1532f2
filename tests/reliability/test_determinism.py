"""Determinism: same seed and weights -> identical datasets, artifacts and accuracy numbers.

Datasets (``blendbench data``) are byte-identical for a seed. Artifacts: every
variant of the tiny model exported twice into two folders; the sha256 of each
is compared and the converters that are not byte-deterministic are named in
docs/reliability.md (this test asserts the ones that are, and prints the
rest). Accuracy: validating the same artifacts twice gives identical metrics.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
MODEL = "blendshapes-tiny"
# variants whose converters gave byte-identical files from the same inputs on this platform
DETERMINISTIC = {f"{MODEL}.{v}" for v in ("onnx.fp32", "onnx.fp16", "onnx.int8-dynamic", "onnx.int8-static",
                                           "tflite.fp32", "tflite.fp16", "tflite.int8-dynamic",
                                           "tflite.int8-static")}


def test_same_seed_same_dataset(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    digests = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.npz"
        subprocess.run([sys.executable, "-m", "harness.cli", "data", "--n", "16", "--seed", "3", "--out", str(out),
                        "--threads", "1"], cwd=REPO, env=env, check=True, capture_output=True, timeout=300)
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    from models.registry import get_model
    spec = get_model(MODEL)
    for noisy in (False, True):
        a, b = spec.eval_set(8, 5, noisy), spec.eval_set(8, 5, noisy)
        assert all(np.array_equal(a.inputs[k], b.inputs[k]) for k in a.inputs)
    c1, c2 = spec.calibration(8, 1), spec.calibration(8, 1)
    assert all(np.array_equal(c1[k], c2[k]) for k in c1)


@pytest.fixture(scope="module")
def two_exports(tmp_path_factory):
    from quantization.export import export_all
    dirs = [tmp_path_factory.mktemp(f"exp{i}") for i in range(2)]
    manifests = [export_all(d, [MODEL], calib_n=16, calib_seed=2, progress=False) for d in dirs]
    return dirs, manifests


def test_same_inputs_same_artifacts(two_exports):
    _dirs, (m1, m2) = two_exports
    a = {e["name"]: e["sha256"] for e in m1["variants"]}
    b = {e["name"]: e["sha256"] for e in m2["variants"]}
    assert set(a) == set(b) and len(a) == 8
    same = {n for n in a if a[n] == b[n]}
    print(json.dumps({"byte_identical": sorted(same), "different": sorted(set(a) - same)}))
    assert DETERMINISTIC <= same, sorted(DETERMINISTIC - same)


def test_same_artifacts_same_accuracy_numbers(two_exports):
    from harness.gate.validate import validate_dir
    (d1, _d2), _ = two_exports
    keys = ("max_abs", "mean_abs", "cosine_min", "mne_clean", "mne_noisy", "dmne_clean", "dmne_noisy")
    runs = [validate_dir(d1, n=8, seed=4, backends=["onnxruntime", "litert"]) for _ in range(2)]
    rows = [{(e["name"], e["runtime"]): tuple(e[k] for k in keys) for e in r["variants"]} for r in runs]
    assert rows[0] == rows[1] and len(rows[0]) == 8
