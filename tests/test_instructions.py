"""Instruction counts: the cachegrind reader, the ISA tags, the exact comparison, which files a night counts, the
history's table (a schema-2 database migrates), and the nightly's step with valgrind stood in for."""
from __future__ import annotations

import datetime as dt
import sqlite3

import pytest

from harness.history import counts as C
from harness.history.migrations import LATEST, MIGRATIONS
from harness.history.store import History
from harness.timing import instructions as I

CG = """desc: I1 cache:
cmd: python -m harness.timing.instructions litert f.tflite 000003
events: Ir
fl=???
fn=xnn_f32_gemm_minmax_ukernel_6x16__asm_amd64_fma3_broadcast
10 600
11 300
fl=other.c
fn=xnn_f32_gemm_minmax_ukernel_6x16__asm_amd64_fma3_broadcast
3 100
fn=xnn_f32_vadd_ukernel__avx_u16
1 50
fn=MlasGemmFloatKernelAvx512F
1 1
summary: 1051
"""


def test_parse_cachegrind_sums_a_function_over_its_files():
    total, by_fn = I.parse_counts(CG)
    assert total == 1051
    assert by_fn["xnn_f32_gemm_minmax_ukernel_6x16__asm_amd64_fma3_broadcast"] == 1000
    with pytest.raises(ValueError, match="summary"):
        I.parse_counts(CG.replace("summary: 1051", ""))


def test_kernel_isa_names_the_tags_of_the_heavy_kernels_only():
    _, by_fn = I.parse_counts(CG)
    assert I.kernel_isa(by_fn) == "avx fma3"                 # the 1-instruction AVX-512 function is under 1 %
    assert I.kernel_isa({"main": 5.0}) == "none named"


def test_valgrind_isa_is_the_hosts_level_up_to_avx2():
    assert I.valgrind_isa("flags\t: fpu sse2 avx avx2 avx512f\n") == "avx2"
    assert I.valgrind_isa("flags\t: fpu sse2 avx\n") == "avx"
    assert I.valgrind_isa("flags\t: fpu sse2\n") == "sse2"


def test_both_counted_runs_have_commands_of_one_length(tmp_path):
    a = I.valgrind_cmd("litert", tmp_path / "m.tflite", 1, tmp_path / "cg.0.out")
    b = I.valgrind_cmd("litert", tmp_path / "m.tflite", 11, tmp_path / "cg.1.out")
    assert [len(x) for x in a] == [len(x) for x in b] and a != b
    tail = a[a.index("harness.timing.instructions") + 1:]
    assert "--cache-sim=no" in a and tail == ["litert", str(tmp_path / "m.tflite"), "000001"]


def _count(ir: float, sha="s1", ver="2.3.0", created="2026-12-20T00:00:00+00:00", kernels=None, ops=None, **kw):
    return {"model": "blendshapes", "variant": "blendshapes.tflite.fp32", "format": "tflite", "precision": "fp32",
            "backend": "litert", "threads": 1, "sha256": sha, "runtime_version": ver, "valgrind_isa": "avx2",
            "kernel_isa": "avx fma3", "valgrind": "3.19.0", "n1": 1, "n2": 3, "ir_n1": 700_000_000,
            "ir_n2": 700_000_000 + 2 * ir, "ir_per_invoke": ir, "seconds": 60.0, "created": created,
            "kernels": kernels or [["xnn_gemm", ir * 0.9], ["xnn_vadd", ir * 0.1]],
            "op_counts": ops or {"FULLY_CONNECTED": 10, "ADD": 4}, **kw}


def test_count_finding_is_exact_and_names_what_changed():
    old = _count(10_000_000)
    assert C.count_finding(old, None) is None
    same = C.count_finding(_count(10_004_000), old)                       # +0.04 %: an A/A count
    assert same["verdict"] == "same" and abs(same["change_pct"] - 0.04) < 1e-9
    grown = _count(10_100_000, sha="s2", kernels=[["xnn_gemm", 9_000_000], ["xnn_vadd", 1_100_000]],
                   ops={"FULLY_CONNECTED": 10, "ADD": 24})
    f = C.count_finding(grown, old)                                       # +1 %, a new file
    assert f["verdict"] == "regression" and f["kind"] == "instructions"
    assert "file sha256 s1 -> s2" in f["detail"] and "ADD 4->24" in f["detail"] and "xnn_vadd +0.100 M" in f["detail"]
    assert C.count_finding(_count(9_900_000, ver="2.4.0"), old)["verdict"] == "improvement"
    f = C.count_finding(_count(10_100_000), old)                          # same file and runtime, +1 %
    assert f["verdict"] == "not reproducible" and "same file and runtime" in f["detail"]
    assert C.count_finding(_count(10_049_000, sha="s2"), old)["verdict"] == "same"     # under 0.5 %


def test_due_counts_changed_first_then_the_weekly_share():
    now = dt.datetime(2026, 12, 22, tzinfo=dt.timezone.utc)
    targets = [{"model": "m", "variant": f"v{i}", "backend": "litert", "sha256": "s"} for i in range(8)]
    old = "2026-12-01T00:00:00+00:00"
    stored = [{**_count(1.0, sha="s", created=old), "model": "m", "variant": f"v{i}"} for i in range(1, 8)]
    stored[0]["sha256"] = "t"                                                # v1: its file changed since
    stored[1]["runtime_version"] = "2.2.0"                                   # v2: the runtime was upgraded
    stored[2]["created"] = "2026-12-21T00:00:00+00:00"                       # v3: counted yesterday
    stored.append({**stored[3], "valgrind_isa": "avx"})                      # another level: no bearing
    due = C.due_counts(targets, stored, {"litert": "2.3.0"}, "avx2", now)
    names = [t["variant"] for t, _ in due]
    assert names[:3] == ["v1", "v2", "v0"]                                  # with a count to compare with first
    assert "file changed" in due[0][1] and "2.2.0 -> 2.3.0" in due[1][1] and due[2][1].startswith("never")
    weekly = [(t["variant"], why) for t, why in due[3:]]
    assert len(weekly) == 2 and all("weekly rotation" in why for _, why in weekly)    # ceil(8 / 7)
    assert "v3" not in names


def test_counts_table_is_added_to_a_schema_2_database(tmp_path):
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    for _v, _name, sql in MIGRATIONS[:2]:
        con.executescript(sql["sqlite"])
    con.execute("INSERT INTO runs (run_id, created, stored, status, n_rows, n_ok, n_failed, n_skipped) "
                "VALUES ('r1', '2026-01-01', '2026-01-01', 'ok', 0, 0, 0, 0)")
    con.execute("PRAGMA user_version=2")
    con.commit()
    con.close()
    with History(db) as h:
        assert h.schema_version() == LATEST >= 3 and [r["run_id"] for r in h.runs()] == ["r1"]
        h.store_count(_count(10_000_000, why="never counted on avx2", machine={"cpu": "x"}))
        got = h.counts("blendshapes", "blendshapes.tflite.fp32", "litert", "avx2")
        assert len(got) == 1 and got[0]["ir_per_invoke"] == 10_000_000 and got[0]["kernels"][0][0] == "xnn_gemm"
        assert got[0]["machine"] == {"cpu": "x"} and h.counts(valgrind_isa="avx") == []


def test_nightly_counts_store_compare_and_stop_at_the_budget(tmp_path, monkeypatch):
    """valgrind stood in for: the first night counts both files, the second finds the grown file."""
    ir = {"a": 10_000_000, "b": 20_000_000}

    def fake_count(path, backend, **kw):
        return {k: v for k, v in _count(ir[path[-1]]).items() if k not in (
            "model", "variant", "format", "precision", "sha256", "created", "op_counts")}
    monkeypatch.setattr(I, "count_file", fake_count)
    monkeypatch.setattr(I, "valgrind_version", lambda: "3.19.0")
    monkeypatch.setattr(I, "runtime_version", lambda b: "2.3.0")
    monkeypatch.setattr(I, "valgrind_isa", lambda cpuinfo=None: "avx2")
    manifest = {"variants": [
        {"name": n, "model": "blendshapes", "format": "tflite", "precision": "fp32", "sha256": f"sha-{n}",
         "path": f"blendshapes/{n}/a" if n == "va" else f"blendshapes/{n}/b"} for n in ("va", "vb")]
        + [{"name": "vt", "model": "blendshapes", "format": "torch", "precision": "fp32", "path": "x.pt"}]}
    db = str(tmp_path / "h.sqlite")
    first = C.nightly_counts(db, tmp_path, manifest, "run1", "this-machine", log=lambda m: None)
    assert first["files"] == 2 and len(first["counted"]) == 2 and first["findings"] == [] and first["left"] == []
    manifest["variants"][0]["sha256"] = "sha-va-2"
    ir["a"] = 10_100_000
    second = C.nightly_counts(db, tmp_path, manifest, "run2", "this-machine", log=lambda m: None)
    assert [c["variant"] for c in second["counted"]] == ["va"]             # vb unchanged, counted yesterday
    (f,) = second["findings"]
    assert f["verdict"] == "regression" and f["change_pct"] == pytest.approx(1.0)
    manifest["variants"][1]["sha256"] = "sha-vb-2"
    manifest["variants"][0]["sha256"] = "sha-va-3"
    left = C.nightly_counts(db, tmp_path, manifest, "run3", "this-machine", budget_s=0.0, log=lambda m: None)
    assert left["counted"] == [] and len(left["left"]) == 2


def test_merge_counts_adds_the_findings_to_the_stored_comparison(tmp_path):
    db = str(tmp_path / "h.sqlite")
    with History(db) as h:
        h.store_run({"run_id": "r1", "created": "2026-12-22T00:00:00+00:00", "rows": [], "steps": []})
    found = {"findings": [{"verdict": "regression", "detail": "x"}, {"verdict": "same"},
                          {"verdict": "not reproducible"}]}
    cmp_ = C.merge_counts(db, "r1", {"regressions": 1, "findings": [{"kind": "status"}], "summary": "1 regression"},
                          found)
    assert cmp_["regressions"] == 2 and len(cmp_["findings"]) == 3 and "instructions: 2 change(s)" in cmp_["summary"]
    with History(db) as h:
        assert h.runs()[0]["regressions"] == 2


def test_the_step_is_skipped_without_valgrind_off_ci_and_in_quick_runs(monkeypatch):
    monkeypatch.setattr(I, "valgrind_version", lambda: None)
    monkeypatch.delenv("CI", raising=False)
    assert "valgrind not installed" in C.counts_skip_reason(False, {"variants": []})
    assert C.counts_skip_reason(True, {"variants": []}).startswith("--quick")
    monkeypatch.setenv("CI", "true")
    assert C.counts_skip_reason(False, {"variants": []}) is None           # under CI a missing valgrind fails


CALLGRIND = """events: Ir
summary: 1000
fn=run_model
0 300
cfn=kernel
calls=4 0
0 600
fn=kernel
0 600
fn=run_model
0 100
"""


def test_parse_callgrind_counts_self_cost_only():
    total, by_fn = I.parse_counts(CALLGRIND)
    assert total == 1000 and by_fn == {"run_model": 400, "kernel": 600}       # the call line's 600 is inclusive


def test_onnx_runtime_invokes_are_counted_between_marks(tmp_path):
    cmd = I.valgrind_cmd("onnxruntime", tmp_path / "m.onnx", 6, tmp_path / "cg.0.out")
    assert "--tool=callgrind" in cmd and "--collect-atstart=no" in cmd
    assert "--tool=cachegrind" in I.valgrind_cmd("litert", tmp_path / "m.tflite", 6, tmp_path / "cg.0.out")
    lib = I.marks_library(tmp_path)
    import ctypes
    ctypes.CDLL(str(lib)).count_toggle()            # outside valgrind a client request does nothing
    assert I.marks_library(tmp_path) == lib          # built once


def test_counts_of_two_methods_are_not_compared():
    two_runs, marked = _count(10_000_000, backend="onnxruntime"), _count(10_000_000, backend="onnxruntime")
    marked["valgrind"] = "3.19.0" + I.MARKED_TAG
    assert C.same_method(two_runs, dict(two_runs)) and not C.same_method(two_runs, marked)
