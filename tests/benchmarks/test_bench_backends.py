"""pytest-benchmark timing of each backend × variant (not in the default test run).

    pytest tests/benchmarks --benchmark-json=bench.json
    pytest tests/benchmarks --benchmark-compare=0001 --benchmark-compare-fail=median:15%

Artifacts: ``BLENDBENCH_BENCH_DIR`` (a directory written by ``blendbench
export``), else the model ``BLENDBENCH_BENCH_MODEL`` (default
``blendshapes-tiny``) is exported to a temp dir first. Each backend runs
in-process with ``BLENDBENCH_BENCH_THREADS`` threads (default 1); torch runs
the registered model. tflite-runtime lives in its own venv (numpy<2) and is
timed by ``blendbench bench`` instead. The harness's own protocol (subprocess
per config, interleaved repeats, bare-loop overhead) is ``blendbench bench``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from harness.gate.accuracy import manifest_variants
from harness.backends import BACKENDS, backends_for

MODEL = os.environ.get("BLENDBENCH_BENCH_MODEL", "blendshapes-tiny")
THREADS = int(os.environ.get("BLENDBENCH_BENCH_THREADS", "1"))
IN_PROCESS = ("torch", "onnxruntime", "litert")


@pytest.fixture(scope="session")
def artifact_dir(tmp_path_factory) -> Path:
    if os.environ.get("BLENDBENCH_BENCH_DIR"):
        return Path(os.environ["BLENDBENCH_BENCH_DIR"])
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("bench-artifacts")
    export_all(out, [MODEL], calib_n=64, progress=False)
    return out


def _cases():
    from quantization.variants import VARIANTS
    cases = [pytest.param("torch", "torch.fp32", id=f"torch-{MODEL}.torch.fp32")]
    for v in VARIANTS:
        for cls in backends_for(v.format):
            cases.append(pytest.param(cls.name, v.key, id=f"{cls.name}-{MODEL}.{v.key}"))
    return cases


@pytest.fixture(scope="session")
def feed():
    from models.registry import get_model
    spec = get_model(MODEL)
    return {t.name: np.ascontiguousarray(a[:1], np.float32) for t, a in
            zip(spec.inputs, (spec.eval_set(1, 0, False).inputs[t.name] for t in spec.inputs))}


@pytest.mark.parametrize("backend,key", _cases())
def test_backend_variant_latency(benchmark, artifact_dir, feed, backend, key):
    from quantization.manifest import load_manifest
    if backend not in IN_PROCESS:
        pytest.skip(f"{backend} runs in its own interpreter or device; time it with `blendbench bench`")
    b = BACKENDS[backend]()
    ok, why = b.available()
    if not ok:
        pytest.skip(why)
    if backend == "torch":
        path, inputs = MODEL, list(feed)
    else:
        found = [v for v in manifest_variants(load_manifest(artifact_dir), artifact_dir)
                 if v.model == MODEL and f"{v.format}.{v.precision}" == key]
        if not found:
            pytest.skip(f"{MODEL}.{key} not in {artifact_dir}")
        path, inputs = found[0].path, found[0].inputs
    b.load(path, THREADS)
    names = [n for n, _, _ in b.input_meta()]
    x = dict(zip(names, (feed[n] for n in inputs)))
    out = b.run(x)
    assert all(np.isfinite(v).all() for v in out.values())
    benchmark.extra_info.update(backend=backend, variant=f"{MODEL}.{key}", threads=THREADS,
                                version=b.version())
    benchmark(b.run, x)
