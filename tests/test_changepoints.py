"""Change points over a stored history: a whole-run shift is the machine (or a regression when the instruction
counts moved with it), a row's step names the file change that coincides with it, a step with nothing changed is
the machine, a quiet row has none; ``blendbench history --load --changes``."""
from __future__ import annotations

import json

import numpy as np

from harness.cli import main
from harness.history.changepoints import find_changes, segment, steps
from harness.history.store import History

ROWS = [("m", f"m.onnx.v{i}", "onnxruntime", 1) for i in range(6)]


def _report(i: int, rng, level: dict, sha: dict, cpu="cpu-a", git="a" * 40) -> dict:
    rows = []
    for key in ROWS:
        p50 = 10.0 * level.get(key[1], 1.0) * float(np.exp(rng.normal(0, 0.01)))
        rows.append({"model": key[0], "variant": key[1], "backend": key[2], "threads": key[3], "status": "ok",
                     "p50_ms": p50, "sha256": sha.get(key[1], "s0")})
    return {"run_id": f"r{i:02d}", "created": f"2026-12-{i + 1:02d}T00:00:00+00:00", "git_sha": git, "mode": "full",
            "device": "this-machine", "machine": {"cpu": cpu, "isa": "avx2"}, "versions": {"onnxruntime": "1.32.0"},
            "rows": rows, "steps": []}


def _history(path, n=14) -> list[dict]:
    """Runs 7..: every row x 1.5 (same files, same commit); runs 10..: v1 x 1.3 with a new file; v2 x 0.8 from
    run 10 on with nothing changed."""
    rng = np.random.default_rng(0)
    reps = []
    for i in range(n):
        common = 1.5 if i >= 7 else 1.0
        level = {k[1]: common for k in ROWS}
        sha = {}
        if i >= 10:
            level["m.onnx.v1"] *= 1.3
            level["m.onnx.v2"] *= 0.8
            sha["m.onnx.v1"] = "s1"
        reps.append(_report(i, rng, level, sha))
    with History(path) as h:
        for r in reps:
            h.store_run(r)
    return reps


def test_segment_finds_a_step_and_leaves_noise_alone():
    rng = np.random.default_rng(1)
    quiet = list(rng.normal(0, 0.01, 20))
    assert segment(quiet) == [] and steps(quiet) == []
    stepped = [x + (np.log(1.2) if i >= 12 else 0.0) for i, x in enumerate(quiet)]
    ((b, pct),) = steps(stepped)
    assert b == 12 and abs(pct - 20) < 3
    assert segment([0.0, 1.0, 0.0]) == []                                   # too short for two segments


def test_whole_run_shift_and_row_steps_are_told_apart(tmp_path):
    _history(tmp_path / "h.sqlite")
    with History(tmp_path / "h.sqlite") as h:
        res = find_changes(h)
    assert res["runs"] == 14 and res["rows"] == 6
    by = {(c["scope"], c["variant"]): c for c in res["changes"]}
    run = by[("run", None)]
    assert run["run_after"] == "r07" and run["cause"] == "machine" and abs(run["step_pct"] - 50) < 5
    v1 = by[("row", "m.onnx.v1")]
    assert v1["run_after"] == "r10" and v1["cause"] == "file" and v1["verdict"] == "slower"
    assert v1["changes"]["sha256"] == "s0 -> s1" and abs(v1["step_pct"] - 30) < 5
    v2 = by[("row", "m.onnx.v2")]
    assert v2["cause"] == "machine" and v2["verdict"] == "machine" and v2["step_pct"] < -15
    assert len(res["changes"]) == 3                                         # v0, v3..v5: no step of their own


def test_a_whole_run_shift_with_moved_counts_is_a_regression(tmp_path):
    _history(tmp_path / "h.sqlite")
    with History(tmp_path / "h.sqlite") as h:
        for created, ir in (("2026-12-06T12:00:00+00:00", 1e7), ("2026-12-08T12:00:00+00:00", 1.2e7)):
            h.store_count({"created": created, "model": "m", "variant": "m.onnx.v0", "backend": "onnxruntime",
                           "threads": 1, "valgrind_isa": "avx2", "n1": 1, "n2": 3, "ir_n1": 1, "ir_n2": 1,
                           "ir_per_invoke": ir})
        run = next(c for c in find_changes(h)["changes"] if c["scope"] == "run")
    assert run["cause"] == "regression" and "m.onnx.v0 on onnxruntime +20.00 %" in run["changes"]["instructions"]


def test_history_command_loads_reports_and_prints_the_changes(tmp_path, capsys):
    rng = np.random.default_rng(2)
    folder = tmp_path / "reports"
    for i in range(8):
        d = folder / f"r{i}"
        d.mkdir(parents=True)
        rep = _report(i, rng, {}, {}, cpu="cpu-b" if i >= 4 else "cpu-a")
        for r in rep["rows"]:
            r["p50_ms"] *= 2.0 if i >= 4 else 1.0
        (d / "report.json").write_text(json.dumps(rep))
    (folder / "r0" / "other.json").write_text("{}")
    db = str(tmp_path / "h.sqlite")
    assert main(["history", "--db", db, "--load", str(folder), "--changes", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("stored 8 run(s)")
    res = json.loads(out[out.index("{"):])
    (run,) = [c for c in res["changes"] if c["scope"] == "run"]
    assert run["run_after"] == "r04" and run["changes"]["cpu"] == "cpu-a -> cpu-b" and run["cause"] == "machine"
    assert main(["history", "--db", db, "--load", str(folder)]) == 0            # stored already: skipped
    assert "skipped 8" in capsys.readouterr().out
    assert main(["history", "--db", db, "--changes"]) == 0
    assert "every row" in capsys.readouterr().out
    assert main(["history", "--db", db, "--load", str(tmp_path / "missing")]) == 2
