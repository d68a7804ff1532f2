"""The release store and the release A/B: tag / list / show, identical files not timed, the verdict rule, a
changed file timed in alternating pairs and judged, the report's section and the nightly's exit code."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from harness.cli import main


@pytest.fixture
def exported(tmp_path):
    from quantization.export import export_all
    a = tmp_path / "A"
    export_all(a, ["blendshapes-tiny"], calib_n=8, progress=False, variants="onnx.fp32")
    return a


def _flip_a_bit(src: Path, dst: Path) -> None:
    """``dst``: a copy of artifact folder ``src`` whose ONNX file has one weight changed in its last bit."""
    import shutil

    import numpy as np
    import onnx
    from onnx import numpy_helper
    from quantization.manifest import sha256_file, write_manifest
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    e = m["variants"][0]
    model = onnx.load(dst / e["path"])
    init = next(t for t in model.graph.initializer if t.data_type == 1 and np.prod(t.dims) > 1)
    arr = numpy_helper.to_array(init).copy()
    arr.reshape(-1).view(np.uint32)[0] ^= 1
    init.CopyFrom(numpy_helper.from_array(arr, init.name))
    onnx.save(model, dst / e["path"])
    e.update(sha256=sha256_file(dst / e["path"]), bytes=(dst / e["path"]).stat().st_size)
    write_manifest(dst, m)


def test_tag_list_show_and_materialize(exported, tmp_path, capsys):
    from harness.release.store import load_release, materialize
    store = str(tmp_path / "store")
    assert main(["release", "tag", "r1", str(exported), "--store", store]) == 0
    doc = load_release("r1", store)
    (e,) = doc["manifest"]["variants"]
    assert (Path(store) / "objects" / e["sha256"][:2] / e["sha256"]).is_file()
    assert doc["runtimes"]["onnxruntime"] and doc["machine"]["isa"] is not None and doc["timing_protocol"]
    assert main(["release", "tag", "r1", str(exported), "--store", store]) == 2       # a name is kept once
    assert "exists" in capsys.readouterr().err
    assert main(["release", "list", "--store", store]) == 0
    assert main(["release", "show", "r1", "--store", store]) == 0
    out = capsys.readouterr().out
    assert "r1" in out and e["sha256"][:12] in out
    back = materialize(doc, tmp_path / "back", store)
    assert (back / e["path"]).read_bytes() == (exported / e["path"]).read_bytes()
    assert main(["release", "show", "nope", "--store", store]) == 2
    assert main(["release", "tag", "../x", str(exported), "--store", store]) == 2


def test_identical_file_is_the_machine_and_is_not_timed(exported, tmp_path):
    from harness.release.ab import release_ab
    from harness.release.store import tag
    store = tmp_path / "store"
    doc = tag("r1", exported, store)
    res = release_ab(exported, doc, store=store, backends=["onnxruntime"], threads=[1], accuracy_n=4)
    (row,) = res["rows"]
    assert row["verdict"] == "machine" and "workers" not in row and "accuracy" not in row
    assert "same sha256" in row["note"] and not res["slower_shipped"]


def test_verdict_rule():
    from harness.release.ab import ab_verdict
    around = lambda r, sd: [math.log(r) + sd * x for x in (-1, -0.5, 0, 0.5, 1, 0.2)]  # noqa: E731
    assert ab_verdict(around(1.10, 0.005))["verdict"] == "SLOWER"
    assert ab_verdict(around(1.00, 0.005))["verdict"] == "SAME"
    assert ab_verdict(around(0.90, 0.005))["verdict"] == "FASTER"
    assert ab_verdict(around(1.02, 0.05))["verdict"] == "UNKNOWN"     # wide: crosses the 3 % band
    assert ab_verdict(around(1.02, 0.002))["verdict"] == "SAME"       # inside the margin: by design not SLOWER
    one = ab_verdict([0.1])
    assert one["verdict"] == "UNKNOWN" and one["lo"] is None


def test_changed_file_is_timed_in_pairs_and_judged(exported, tmp_path):
    from harness.release.ab import release_ab
    from harness.release.store import tag
    from harness.report.release_ab import ab_rows, release_ab_tables
    store = tmp_path / "store"
    doc = tag("r1", exported, store)
    _flip_a_bit(exported, tmp_path / "B")
    cfg = {"workers": 2, "min_pairs": 20, "min_s": 0.02, "max_s": 1.0, "warmup_s": 0.02, "max_rounds": 1}
    res = release_ab(tmp_path / "B", doc, store=store, backends=["onnxruntime"], threads=[1], cfg=cfg,
                     accuracy_n=4)
    (row,) = res["rows"]
    assert not row["identical"] and row["why"] == "differs: sha256"
    assert row["workers"] == 2 and row["pairs"] >= 40 and row["call"] == "bare"
    assert row["lo"] < row["ratio"] < row["hi"] and row["verdict"] in ("SAME", "UNKNOWN", "SLOWER", "FASTER")
    if row["verdict"] == "UNKNOWN":
        assert "still UNKNOWN after 1 round(s)" in row["note"]
    acc = row["accuracy"]
    assert acc["samples"] == 8 and acc["verdict"] in ("SAME", "UNKNOWN", "WORSE", "BETTER")
    (x,) = ab_rows(res)
    assert x["shipped"] and x["verdict"] == row["verdict"]
    (title, cols, rows, note) = release_ab_tables({"release_ab": res})[0]
    assert title == "Release A/B" and rows[0][6] == row["verdict"] and "r1" in note


def test_slower_shipped_row_makes_the_nightly_exit_1(tmp_path):
    from harness.nightly import run_summary
    row = {"model": "m", "variant": "m.onnx.fp32", "format": "onnx", "precision": "fp32", "backend": "onnxruntime",
           "threads": 1, "status": "ok", "reason": ""}
    ab = {"release": {"name": "r1"}, "rows": [], "counts": {}, "slower_shipped": ["m.onnx.fp32 onnxruntime t=1"]}
    rep = {"run_id": "x", "rows": [row], "release_ab": ab}
    res = {"report": rep, "comparison": None, "failed_steps": [], "seconds": 1.0, "run_dir": tmp_path}
    line, status = run_summary(res)
    assert status == 1 and "SLOWER than release r1" in line
    rep["release_ab"] = {**ab, "slower_shipped": []}
    assert run_summary(res)[1] == 0


def test_release_ab_bad_input(exported, tmp_path, capsys):
    store = str(tmp_path / "store")
    assert main(["release", "ab", str(exported), "--store", store]) == 2       # nothing tagged
    assert "no release" in capsys.readouterr().err
    main(["release", "tag", "r1", str(exported), "--store", store])
    assert main(["release", "ab", str(exported), "--store", store, "--backends", "tinygrad"]) == 2
    assert main(["release", "ab", str(tmp_path / "none"), "--store", store]) == 2


def test_pair_statistic_ignores_a_preempted_invoke():
    from harness.history.statistic import pair_log_ratio
    a = [10.0] * 9 + [50.0]                 # one invoke of A preempted
    b = [11.0] * 10
    assert pair_log_ratio(a, b) == pytest.approx(math.log(1.1))


def test_a_runtime_change_is_timed_even_for_the_same_bytes(exported, tmp_path):
    from harness.release.ab import plan
    from harness.release.store import tag
    from quantization.manifest import load_manifest
    doc = tag("r1", exported, tmp_path / "store")
    here = load_manifest(exported)
    (same,) = plan(here, exported, doc, exported, backends=["onnxruntime"])
    assert same["identical"]
    (moved,) = plan(here, exported, doc, exported, backends=["onnxruntime"], versions={"onnxruntime": "0.0.1"})
    assert not moved["identical"] and "runtime" in moved["why"] and moved["runtime_b"] == "0.0.1"
    assert plan(here, exported, doc, exported, backends=["onnxruntime"], measured=set()) == []
