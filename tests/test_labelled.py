"""Labelled real-data formats: iBUG .pts / 478-point JSON images for the landmark task (NME, 300-W way) and
landmarks146 + coeffs .npz for the blendshape task; scored per variant beside the synthetic MNE."""
from __future__ import annotations

import json

import numpy as np
import pytest

from harness.timing.bench import run_bench
from harness.cli import main
from models.blendshapes import labelled as bs
from models.errors import BadInput
from models.landmarks import labelled as lm
from models.landmarks.tracking import map_points


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory):
    return lm.write_fixture(tmp_path_factory.mktemp("labelled"), n=4)


def test_pts_round_trip_and_bad_files(tmp_path):
    pts = np.random.default_rng(0).uniform(10, 200, (68, 2))
    lm.write_pts(tmp_path / "a.pts", pts)
    assert np.allclose(lm.read_pts(tmp_path / "a.pts"), pts, atol=1e-3)
    (tmp_path / "b.pts").write_text("version: 1\nn_points: 5\n{\n1 2\n}\n")
    with pytest.raises(BadInput, match="68"):
        lm.read_pts(tmp_path / "b.pts")
    (tmp_path / "c.json").write_text(json.dumps({"landmarks": [[1, 2]] * 10}))
    with pytest.raises(BadInput, match="478"):
        lm.read_json478(tmp_path / "c.json")


def test_fixture_loads_both_formats_and_the_truth_scores_zero(fixture_dir):
    es = lm.load_dir(fixture_dir)
    assert es.inputs["image"].shape == (4, 256, 256, 3) and set(es.extra["formats"]) == {"pts68", "json478"}
    assert 0 <= es.inputs["image"].min() and es.inputs["image"].max() <= 1
    # a perfect prediction: the 478 labels of the JSON images mapped into their crops
    js = [i for i, f in enumerate(es.extra["formats"]) if f == "json478"]
    truth = [lm.read_json478(fixture_dir / es.extra["names"][i].replace(".png", ".json")) for i in js]
    pred = np.zeros((4, 478, 3), np.float32)
    for i, t in zip(js, truth):
        pred[i] = map_points(np.hstack([t, np.zeros((478, 1))]), es.extra["matrices"][i])
    sc = lm.score({"landmarks": pred}, es)
    assert all(sc["per_image"][es.extra["names"][i]] < 1e-3 for i in js)
    assert all(v > 5 for k, v in sc["per_image"].items() if k not in {es.extra["names"][i] for i in js})


def test_a_folder_without_labels_is_bad_input(tmp_path, fixture_dir):
    import shutil
    shutil.copy(next(fixture_dir.glob("*.png")), tmp_path / "x.png")
    with pytest.raises(BadInput, match="no label file"):
        lm.load_dir(tmp_path)
    with pytest.raises(BadInput, match="not a folder"):
        lm.load_dir(tmp_path / "none")


def test_eval_data_npz(tmp_path):
    rng = np.random.default_rng(0)
    c = rng.uniform(0, 1, (6, 52)).astype(np.float32)
    np.savez(tmp_path / "d.npz", landmarks146=rng.normal(size=(6, 146, 2)).astype(np.float32), coeffs=c)
    es = bs.load_npz(tmp_path / "d.npz")
    sc = bs.score({"blendshapes": c + 0.1}, es)
    assert sc["mae"] == pytest.approx(0.1, abs=1e-5) and sc["n"] == 6 and len(sc["per_output"]) == 51
    np.savez(tmp_path / "bad.npz", landmarks146=np.zeros((3, 146, 2)))
    with pytest.raises(BadInput, match="coeffs"):
        bs.load_npz(tmp_path / "bad.npz")


def test_bench_scores_every_variant_on_the_labelled_sets(tmp_path, fixture_dir):
    from quantization.export import export_all
    art = tmp_path / "art"
    export_all(art, ["landmarks-tiny", "blendshapes-tiny"], calib_n=4, progress=False, variants="onnx.fp32")
    rng = np.random.default_rng(1)
    np.savez(tmp_path / "d.npz", landmarks146=rng.uniform(50, 200, (5, 146, 2)).astype(np.float32),
             coeffs=rng.uniform(0, 1, (5, 52)).astype(np.float32))
    res = run_bench(art, backends=["onnxruntime", "torch"], threads=(1,), quick=True, progress=False, n_eval=4,
                    eval_images=fixture_dir, eval_data=tmp_path / "d.npz")
    rows = {(r["variant"], r["backend"]): r for r in res["rows"]}
    lmk = rows[("landmarks-tiny.onnx.fp32", "onnxruntime")]
    ref = rows[("landmarks-tiny.torch.fp32", "torch")]
    assert lmk["real_metric"] == "nme68_inner" and lmk["real_n"] == 4 and lmk["real_value"] > 0
    assert lmk["real_value"] == pytest.approx(ref["real_value"], rel=1e-3)
    assert rows[("blendshapes-tiny.onnx.fp32", "onnxruntime")]["real_metric"] == "coef_mae"
    from harness.gate.labelled import report_table
    ((title, _, table, _),) = report_table({"rows": res["rows"]})
    assert title.startswith("Labelled data") and len(table) == 4
    assert main(["bench", str(art), "--eval-images", str(tmp_path / "none")]) == 2
