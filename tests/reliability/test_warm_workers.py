"""Workers forked from a warm parent (harness.workers.worker_server) behave like spawned ones.

Each job gets a process of its own (a new pid every time), the same numbers as a fresh interpreter, a
hang is killed at its timeout without taking the parent down, and a parent that died costs a spawn,
never a row.
"""
from __future__ import annotations

import numpy as np
import pytest

from harness.workers import runner

from harness.workers import warm_pool
from harness.backends import resolve_backend
from harness.workers.runner import run_worker


@pytest.fixture(scope="module")
def job(tiny_artifacts, tmp_path_factory):
    from harness.gate.accuracy import manifest_variants
    from quantization.manifest import load_manifest
    v = next(v for v in manifest_variants(load_manifest(tiny_artifacts), tiny_artifacts) if v.format == "onnx")
    src = tmp_path_factory.mktemp("warm") / "in.npz"
    rng = np.random.default_rng(0)
    np.savez(src, landmarks=rng.normal(128, 30, (4, 146, 2)).astype(np.float32))
    return {"artifact": v.path, "inputs": v.inputs, "outputs": v.outputs, "src": str(src)}


def _run(backend, job, tmp_path, name, timeout=60):
    dst = tmp_path / f"{name}.npz"
    res = run_worker(backend, {k: job[k] for k in ("artifact", "inputs", "outputs")} | {"run": [[job["src"], str(dst)]]},
                     timeout=timeout)
    out = dict(np.load(dst)) if dst.is_file() else None
    return res, out


def test_warm_and_cold_workers_agree_and_every_job_has_its_own_process(job, tmp_path, monkeypatch):
    ort = resolve_backend("onnxruntime")()
    a, out_a = _run(ort, job, tmp_path, "a")
    b, out_b = _run(ort, job, tmp_path, "b")
    monkeypatch.setattr(runner, "WARM", False)
    c, out_c = _run(ort, job, tmp_path, "c")
    assert a["status"] == b["status"] == c["status"] == "ok"
    assert len({a["pid"], b["pid"], c["pid"]}) == 3
    for k in out_a:
        assert np.array_equal(out_a[k], out_b[k]) and np.array_equal(out_a[k], out_c[k])


def test_a_hang_is_killed_and_the_parent_serves_the_next_job(job, tmp_path):
    hang = resolve_backend("doubles:HangingBackend")()
    res, _ = _run(hang, job, tmp_path, "hang", timeout=3)
    assert res["status"] == "failed" and res["reason"] == "timeout after 3s"
    again, _ = _run(hang, job, tmp_path, "again", timeout=3)
    assert again["reason"] == "timeout after 3s"


def test_a_dead_parent_costs_a_spawn_not_a_row(job, tmp_path):
    ort = resolve_backend("onnxruntime")()
    _run(ort, job, tmp_path, "first")
    for pool in warm_pool._idle.values():
        for srv in pool:
            srv.proc.kill()
            srv.proc.wait()
    res, out = _run(ort, job, tmp_path, "after")
    assert res["status"] == "ok" and out is not None


def test_a_parent_that_breaks_mid_request_falls_back_to_a_fresh_interpreter(job, tmp_path, monkeypatch):
    def broken(self, timeout):
        raise EOFError("worker server exited")
    monkeypatch.setattr(warm_pool._Server, "read", broken)
    res, out = _run(resolve_backend("onnxruntime")(), job, tmp_path, "cold")
    assert res["status"] == "ok" and out is not None
