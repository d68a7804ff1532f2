"""A slow engine's held-out outputs kept between benches (harness.gate.kept_outputs)."""
from __future__ import annotations

import os
import time

import numpy as np

from harness.gate import eval_cache

from harness.gate import kept_outputs

MODEL = "blendshapes-tiny"


def test_kept_outputs_round_trip_and_key(tmp_path):
    npz = tmp_path / "clean.npz"
    np.savez(npz, x=np.arange(6, dtype=np.float32))
    sha_in = kept_outputs.inputs_sha256({"clean": npz})
    out = {"clean": {"coef": np.ones((2, 3), np.float32)}, "noisy": {"coef": np.zeros((2, 3), np.float32)}}
    kept_outputs.write_entry(tmp_path, "abc", "opencl-x", "1.0", 1, sha_in, out)
    got, when = kept_outputs.read_entry(tmp_path, "abc", "opencl-x", "1.0", 1, sha_in)
    assert set(got) == {"clean", "noisy"} and np.array_equal(got["clean"]["coef"], out["clean"]["coef"])
    assert abs(when - time.time()) < 60
    for other in (("abd", "1.0", 1, sha_in), ("abc", "1.1", 1, sha_in), ("abc", "1.0", 2, sha_in),
                  ("abc", "1.0", 1, "other-inputs")):
        f, ver, t, s = other
        assert kept_outputs.read_entry(tmp_path, f, "opencl-x", ver, t, s) is None
    assert kept_outputs.read_entry(tmp_path, None, "opencl-x", "1.0", 1, sha_in) is None      # no sha256: never kept
    (p,) = (tmp_path / kept_outputs.DIRNAME).glob("*.npz")
    old = time.time() - (kept_outputs.KEEP_DAYS + 1) * 86400
    os.utime(p, (old, old))
    assert kept_outputs.read_entry(tmp_path, "abc", "opencl-x", "1.0", 1, sha_in) is None and not p.exists()


def test_a_slow_engine_reuses_its_kept_outputs_only_when_its_first_samples_match(tmp_path, monkeypatch):
    from harness.backends.onnxruntime_backend import OnnxRuntimeBackend
    from harness.timing.bench import run_bench
    from quantization.export import export_all
    art = tmp_path / "art"
    export_all(art, [MODEL], variants="onnx.fp32", progress=False)
    monkeypatch.setattr(OnnxRuntimeBackend, "eval_n", 64, raising=False)     # a slow engine, as OpenCL's

    import harness.timing.outputs as bench_mod     # where a row measures its own outputs
    spawned = []                    # accuracy workers of their own (the kept check runs in the timing worker)
    real_measure = bench_mod.measure
    monkeypatch.setattr(bench_mod, "measure", lambda *a, **k: spawned.append(1) or real_measure(*a, **k))

    def bench():
        eval_cache.clear()          # as in a new nightly: nothing from this process's validate
        spawned.clear()
        rows = run_bench(art, backends=["onnxruntime"], threads=(1,), quick=True, progress=False, n_eval=64)["rows"]
        (row,) = [r for r in rows if r["variant"].endswith("onnx.fp32")]
        return row

    first = bench()
    assert first["status"] == "ok" and "kept" not in (first.get("accuracy_note") or "")
    (kept,) = (art / kept_outputs.DIRNAME).glob("*.npz")
    second = bench()
    assert second["status"] == "ok" and second["accuracy_note"].startswith("outputs kept from") and not spawned
    assert second["dmne"] == first["dmne"] and second["max_abs"] == first["max_abs"]
    # the kept numbers no longer what the engine gives on its first samples: the whole sets run again
    with np.load(kept) as z:
        wrong = {k: z[k] + np.float32(0.5) for k in z.files}
    np.savez(kept, **wrong)
    third = bench()
    assert third["status"] == "ok" and "kept" not in (third.get("accuracy_note") or "")
    assert third["max_abs"] == first["max_abs"] and len(spawned) == 1


def test_validate_in_a_nightly_keeps_its_outputs_and_stands_on_them_only_when_a_subset_reruns_bit_identical(tmp_path):
    from harness.gate.row_checks import FULL_CHECK_EVERY
    from harness.gate.validate import validate_dir
    from quantization.export import export_all
    art = tmp_path / "art"
    export_all(art, [MODEL], variants="onnx.fp32", progress=False)
    name = f"{MODEL}.onnx.fp32"
    import zlib
    full_slot = zlib.crc32(f"{name}/onnxruntime".encode()) % FULL_CHECK_EVERY
    slot = (full_slot + 1) % FULL_CHECK_EVERY          # a night this check may stand on kept outputs

    def check(night_slot):
        eval_cache.clear()
        res = validate_dir(art, n=64, backends=["onnxruntime"], keep={"seed": 11, "slot": night_slot})
        (e,) = [e for e in res["variants"] if e["name"] == name]
        return e

    first = check(slot)
    assert first["passed"] and not first["accuracy_note"]
    (kept,) = (art / kept_outputs.DIRNAME).glob("*.npz")
    second = check(slot)
    assert second["accuracy_note"].startswith("outputs kept from") and second["max_abs"] == first["max_abs"]
    assert not check(full_slot)["accuracy_note"]        # its full-check night: the whole sets, kept again
    with np.load(kept) as z:
        wrong = {k: z[k] + np.float32(0.5) for k in z.files}
    np.savez(kept, **wrong)
    third = check(slot)                                  # the subset differs: the whole sets run again
    assert not third["accuracy_note"] and third["max_abs"] == first["max_abs"]
    assert validate_dir(art, n=64, backends=["onnxruntime"])["variants"][0].get("accuracy_note") is None


def test_litert_workers_deny_amx_so_xnnpack_takes_its_vnni_int8_kernels(tmp_path):
    import platform
    import subprocess
    import sys

    import pytest
    if platform.system() != "Linux" or platform.machine() != "x86_64":
        pytest.skip("AMX tile permission (arch_prctl) and its seccomp filter exist on x86-64 Linux only")
    code = ("import ctypes; from harness.backends.litert import LiteRTBackend; print(LiteRTBackend().worker_setup()); "
            "libc = ctypes.CDLL(None, use_errno=True); r = libc.syscall(158, 0x1023, 18); print(r, ctypes.get_errno())")
    env = {**os.environ, "BLENDBENCH_XNNPACK_AMX": ""}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.split("\n")[:2] == ["AMX denied", "-1 1"]       # arch_prctl(ARCH_REQ_XCOMP_PERM): EPERM
    from harness.timing.bench import run_bench
    from quantization.export import export_all
    export_all(tmp_path, [MODEL], variants="tflite.fp32", progress=False)
    (row,) = [r for r in run_bench(tmp_path, backends=["litert"], threads=(1,), quick=True, accuracy=False,
                                   progress=False, protocol={"min_runs": 5, "min_s": 0.01})["rows"]]
    assert row["status"] == "ok" and row["worker_setup"] == "AMX denied"       # the row says what its worker did
    env["BLENDBENCH_XNNPACK_AMX"] = "1"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.split("\n")[0] == "AMX allowed"


def test_a_registered_models_heldout_sets_are_kept_on_disk_and_rebuilt_when_the_source_differs(tmp_path, monkeypatch):
    from dataclasses import replace

    from models.registry import get_model
    monkeypatch.setattr(eval_cache, "DISK", tmp_path)
    monkeypatch.delenv(eval_cache.DISK_ENV, raising=False)
    spec, made = get_model(MODEL), []

    def make():
        made.append(1)
        return {s: spec.eval_set(4, 3, s == "noisy") for s in ("clean", "noisy")}

    first = eval_cache.sets(spec, 4, 3, make)
    (kept,) = tmp_path.glob(f"{MODEL}-n4-s3-*.pkl")
    eval_cache.clear()                          # a new process
    again = eval_cache.sets(spec, 4, 3, make)
    assert made == [1] and np.array_equal(again["noisy"].inputs["landmarks"], first["noisy"].inputs["landmarks"])
    eval_cache.clear()
    monkeypatch.setattr(eval_cache, "_provenance", lambda: "other source")
    eval_cache.sets(spec, 4, 3, make)
    assert made == [1, 1] and not kept.exists() and len(list(tmp_path.glob("*.pkl"))) == 1   # the old one removed
    eval_cache.clear()
    outside = replace(spec, eval_set=lambda n, seed, noisy: spec.eval_set(n, seed, noisy))   # not the project's code
    assert eval_cache.disk_path(outside, 4, 3) is None
    monkeypatch.setenv(eval_cache.DISK_ENV, "0")
    assert eval_cache.disk_path(spec, 4, 3) is None
