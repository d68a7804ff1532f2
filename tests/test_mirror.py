"""Mirror averaging of landmark passes: the twins of the canonical mesh, the mapping back, the pipeline's switch."""
import json

import numpy as np
import pytest

from harness.cli import main
from models.landmarks.mirror import mirror_average, twin_index, unmirror
from models.landmarks.renderer import egl_available

TINY = ("landmarks-tiny", "blendshapes-tiny")
ok, why = egl_available()


def test_twins_pair_left_with_right():
    i = twin_index()
    assert np.array_equal(i[i], np.arange(478)) and (i == np.arange(478)).sum() == 28
    assert (i[33], i[263], i[468], i[473]) == (263, 33, 473, 468)     # outer eye corners, iris centres


def test_unmirror_undoes_a_mirror():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 256, (2, 478, 3)).astype(np.float32)
    seen = pts[:, twin_index()].copy()
    seen[..., 0] = 256 - seen[..., 0]
    assert np.allclose(unmirror(seen, 256), pts, atol=1e-4)

    def equivariant(images):            # a "model" that reads the points off the image it is given
        return np.stack([pts[0] if im[0, 0, 0] == 1 else seen[0] for im in images])
    img = np.zeros((1, 256, 256, 3), np.float32)
    img[0, 0, 0, 0] = 1                 # top left: its mirror image has the mark top right
    assert np.allclose(mirror_average(equivariant, img), pts[:1], atol=1e-4)


@pytest.mark.skipif(not ok, reason=f"EGL unavailable: {why}")
def test_shipped_model_on_mirrored_renders_maps_back_without_bias():
    import torch

    from models.landmarks.task import make_eval_set, predict
    from models.registry import load_model
    torch.set_num_threads(1)
    model = load_model("landmarks")
    es = make_eval_set(8, 3, False, split="val")
    x, truth = es.inputs["image"], es.extra["landmarks"][..., :2]
    direct = predict(model, x)[..., :2]
    back = unmirror(predict(model, np.ascontiguousarray(x[:, :, ::-1])), 256)[..., :2]
    assert abs((back - truth)[..., 0].mean()) < 0.5            # x -> W - x in pixel-corner units (W - 1: -0.8 px)
    err = lambda p: np.linalg.norm(p - truth, axis=-1).mean()  # noqa: E731
    assert err(back) < 1.3 * err(direct) and err(0.5 * (direct + back)) < err(direct) * 1.05


def test_run_mirrors_a_picture_unless_told_not_to(tmp_path, capsys):
    import skimage.data
    from PIL import Image
    p = tmp_path / "astronaut.png"
    Image.fromarray(skimage.data.astronaut()).save(p)
    docs = {}
    for how in ("on", "off"):         # the shipped landmark model (the tiny one puts every point in one place)
        args = ["run", str(p), "--blendshapes", TINY[1], "--json", "--box", "150,60,300,240"]
        assert main(args + ([] if how == "on" else ["--mirror", "off"])) == 0
        (docs[how],) = json.loads(capsys.readouterr().out)
    assert docs["on"]["mirror"] is True and docs["off"]["mirror"] is False
    assert docs["on"]["landmark_passes"] == 2
    assert not np.allclose(docs["on"]["landmarks"], docs["off"]["landmarks"])


def test_a_picture_with_two_passes_runs_the_box_crop_once_and_mirrors_the_tracked_crop():
    from harness.pipeline import Pipeline
    img = np.random.default_rng(0).integers(0, 256, (360, 360, 3), dtype=np.uint8)
    runs = {}
    for mirror, passes in ((True, 2), (False, 2), (True, 1)):
        p = Pipeline(*TINY, box=(100, 80, 260, 240), passes=passes, mirror=mirror)
        stage, calls = p.landmark_stage, []
        p.landmark_stage = lambda x, _s=stage, _c=calls: _c.append(1) or _s(x)
        res = p(img)
        runs[(mirror, passes)] = (len(calls), res.passes, res.mirror)
    # the tiny landmark model may give points no tracked crop can be made from: then the first pass is the result
    two = runs[(True, 2)]
    assert two in ((3, 2, True), (1, 1, False))
    assert runs[(False, 2)][0] == runs[(False, 2)][1] and runs[(False, 2)][2] is False
    assert runs[(True, 1)] == (2, 1, True)
