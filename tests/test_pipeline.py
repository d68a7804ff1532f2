"""Pipeline: image -> crop -> landmarks -> 146 -> blendshapes; crop geometry; bad images; blendbench run."""
import json

import numpy as np
import pytest
from PIL import Image

from harness.cli import main
from harness.pipeline import Crop, Pipeline, load_image
from models.errors import BadInput

TINY = ("landmarks-tiny", "blendshapes-tiny")


@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    import skimage.data
    p = tmp_path_factory.mktemp("img") / "astronaut.png"
    Image.fromarray(skimage.data.astronaut()).save(p)
    return p


@pytest.fixture(scope="module")
def pipe():
    return Pipeline(*TINY)


def test_one_image_gives_52_scores_in_unit_range(pipe, photo):
    res = pipe(load_image(photo))
    assert len(res.blendshapes) == 52 and list(res.blendshapes)[0] == "_neutral"
    v = np.array(list(res.blendshapes.values()))
    assert ((v >= 0) & (v <= 1)).all()
    assert res.landmarks.shape == (478, 3) and np.isfinite(res.landmarks).all()
    assert np.allclose(res.rotation @ res.rotation.T, np.eye(3), atol=1e-5)


def test_crop_maps_back_to_image_pixels():
    ys, xs = np.mgrid[0:400, 0:600]
    blob = np.exp(-((xs + 0.5 - 350.0) ** 2 + (ys + 0.5 - 180.0) ** 2) / (2 * 6.0 ** 2))
    img = np.repeat((255 * blob)[..., None], 3, -1).astype(np.uint8)
    for crop in (Crop.centre(600, 400), Crop.from_box((300, 120, 420, 260), 1.5), Crop(100.0, -50.0, 700.0)):
        c = crop.apply(img)[..., 0].astype(float)
        cy, cx = np.mgrid[0:256, 0:256]
        centre = np.array([[(c * cx).sum() / c.sum() + 0.5, (c * cy).sum() / c.sum() + 0.5, 0.0]])
        assert np.abs(crop.to_image(centre)[0, :2] - (350.0, 180.0)).max() < 0.3, crop


def test_box_crop_is_used(photo):
    p = Pipeline(*TINY, box=(150, 50, 300, 250), margin=1.0, passes=1)
    res = p(load_image(photo))
    assert (res.crop.x0, res.crop.y0, res.crop.side) == (125.0, 50.0, 200.0)


def test_image_modes_are_converted(tmp_path):
    rng = np.random.default_rng(0)
    cases = {"gray.png": Image.fromarray(rng.integers(0, 255, (64, 80), dtype=np.uint8)),
             "rgba.png": Image.fromarray(rng.integers(0, 255, (64, 80, 4), dtype=np.uint8), "RGBA"),
             "g16.png": Image.fromarray(rng.integers(0, 65535, (64, 80), dtype=np.uint16)),
             "pal.gif": Image.fromarray(rng.integers(0, 255, (64, 80, 3), dtype=np.uint8)).convert("P")}
    for name, im in cases.items():
        im.save(tmp_path / name)
        a = load_image(tmp_path / name)
        assert a.shape == (64, 80, 3) and a.dtype == np.uint8, name
    a16 = load_image(tmp_path / "g16.png")
    assert a16.max() > 200                     # scaled from 16 bits, not clipped or truncated


def test_bad_images_raise_badinput(tmp_path, photo):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_text("not a picture\n")
    data = photo.read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 3])
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "tiny.png")
    for name, words in (("missing.png", "not found"), ("empty.png", "empty"), ("text.png", "not an image"),
                        ("cut.png", "truncated"), ("tiny.png", "too small")):
        with pytest.raises(BadInput, match=words) as e:
            load_image(tmp_path / name)
        assert name in str(e.value) and "\n" not in str(e.value)


def test_cli_json_and_overlay(tmp_path, photo, capsys):
    ov = tmp_path / "ov.png"
    assert main(["run", str(photo), "--landmarks", TINY[0], "--blendshapes", TINY[1], "--json", "--no-detector",
                 "--overlay", str(ov)]) == 0
    (doc,) = json.loads(capsys.readouterr().out)          # a list of faces; --no-detector: the centred crop's
    assert np.array(doc["landmarks"]).shape == (478, 3) and doc["box"] is None and doc["score"] is None
    assert len(doc["blendshapes"]) == 52 and np.array(doc["rotation"]).shape == (3, 3)
    assert ov.is_file() and np.asarray(Image.open(ov)).shape[2] == 3


def test_cli_text_output_and_bad_file(tmp_path, photo, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(photo), "--landmarks", TINY[0], "--blendshapes", TINY[1], "--top", "3",
                 "--detector", "detector-tiny"]) == 0
    out = capsys.readouterr().out
    assert "overlay: astronaut.landmarks.png" in out and (tmp_path / "astronaut.landmarks.png").is_file()
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    assert main(["run", str(tmp_path / "bad.jpg"), "--landmarks", TINY[0], "--blendshapes", TINY[1]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "bad.jpg" in err[0]


def test_pre_post_timing_for_the_budget():
    from harness.pipeline import measure_pre_post_ms
    t = measure_pre_post_ms(n=5)
    assert t["n"] == 5 and 0 < t["p50_ms"] <= t["p90_ms"]


def _full_frame_warp(img, m):
    """warp_to_crop as it was (whole frame, fractional INTER_AREA shrink): the reference."""
    import cv2
    from harness.pipeline import CROP
    m = np.vstack([m, [0, 0, 1]])
    h, w = img.shape[:2]
    f = 1.0 / float(np.sqrt(abs(np.linalg.det(m[:2, :2]))))
    if f > 1.5:
        sw, sh = max(1, int(round(w / f))), max(1, int(round(h / f)))
        img = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)
        m = m @ np.diag([w / sw, h / sh, 1.0])
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    return cv2.warpAffine(img, (np.linalg.inv(half) @ m @ half)[:2], (CROP, CROP), flags=cv2.INTER_LINEAR)


@pytest.mark.parametrize("side,roll", [(200, 0.0), (230, 20.0), (700, 0.0), (900, -35.0)])
def test_region_warp_matches_the_full_frame_warp(side, roll):
    """Only the crop's region is resampled, and a strong shrink averages whole pixel blocks: the same
    pixels as warping the whole frame with fractional area averaging, within a grey level."""
    from harness.pipeline import CROP, warp_to_crop
    ys, xs = np.mgrid[0:960, 0:1280] / 40.0
    img = np.stack([np.sin(xs) * np.cos(ys), np.sin(0.7 * xs + ys), np.cos(1.3 * ys - 0.4 * xs)], -1)
    img = (127.5 + 127 * img).astype(np.uint8)         # smooth texture: sub-pixel grid shifts stay small
    a, k = np.deg2rad(roll), CROP / side
    r = k * np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    m = np.hstack([r, (np.array([CROP / 2, CROP / 2]) - r @ [600, 500])[:, None]])
    d = np.abs(warp_to_crop(img, m).astype(int) - _full_frame_warp(img, m).astype(int))
    if side < 384:                                     # no shrink: the same bilinear taps
        assert d.max() <= 1
    else:                                              # whole-block vs fractional area averaging; the frame's
        assert np.percentile(d, 99) <= 1 and d.mean() < 1.0   # edge (black beyond) may differ more
    off = m.copy()
    off[:, 2] += 5000                                  # the crop lies wholly outside the frame: black
    assert not warp_to_crop(img, off).any()


def test_faces_from_the_detector_each_get_their_own_crop(photo, monkeypatch):
    """Pipeline.faces: one Result per detected box (box, score, landmarks in the image), best first."""
    from models.detector.detect import Detection
    pipe = Pipeline(*TINY, detector="detector-tiny")
    found = [Detection((150.0, 60.0, 300.0, 240.0), 0.97), Detection((20.0, 300.0, 80.0, 370.0), 0.71)]
    monkeypatch.setattr(type(pipe.detector_stage), "__call__", lambda self, img, n=1, t=None, **kw: found[:n])
    img = load_image(photo)
    faces = pipe.faces(img, 2)
    assert [f.score for f in faces] == [0.97, 0.71] and faces[1].box == (20.0, 300.0, 80.0, 370.0)
    assert "detect" in faces[0].ms and faces[0].to_json()["box"] == [150.0, 60.0, 300.0, 240.0]
    assert np.abs(faces[0].crop.corners() - faces[1].crop.corners()).max() > 50       # each face its own crop
    assert len(pipe.faces(img, 1)) == 1


def test_cli_max_faces_json_is_a_list(tmp_path, photo, capsys):
    assert main(["run", str(photo), "--landmarks", TINY[0], "--blendshapes", TINY[1], "--json",
                 "--detector", "detector-tiny", "--max-faces", "3"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert isinstance(doc, list) and len(doc) <= 3
    for f in doc:
        assert len(f["box"]) == 4 and 0 <= f["score"] <= 1 and len(f["blendshapes"]) == 52
    assert main(["run", str(photo), "--max-faces", "0"]) == 2


def test_mediapipe_files_run_through_their_adapters(photo):
    """MediaPipe's landmark file (three outputs) runs as the landmark stage through the importer's adapter, with
    the warning that our blendshape model reads our placement; its blendshape file lacks the head rotation."""
    from harness.imports.baselines import locate
    found = locate()
    if not found.ok:
        pytest.skip(found.reason)
    pipe = Pipeline(str(found.path("landmarks")), TINY[1], box=(150, 40, 300, 220))
    assert pipe.landmark_stage.adapter == "mediapipe-landmarks" and "r = 0.24" in pipe.definition_note
    res = pipe(load_image(photo))
    assert res.landmarks.shape == (478, 3) and np.isfinite(res.landmarks).all()
    assert Pipeline(*TINY).definition_note is None
    with pytest.raises(BadInput, match="no rotation6d output"):
        Pipeline(TINY[0], str(found.path("blendshapes")))


def test_definition_adapter_is_fitted_once_per_landmark_file(photo, tmp_path, monkeypatch):
    """--definition-adapter auto: fitted on renders through a foreign landmark file, kept by its sha256 and
    loaded the next time; none: no adapter (and the warning); a missing file: a clear error."""
    from harness.imports.baselines import locate
    from harness.pipeline.definition import pipeline_definition as resolve
    from models.landmarks.renderer import egl_available
    found, (egl, why) = locate(), egl_available()
    if not found.ok:
        pytest.skip(found.reason)                       # MediaPipe's files not fetched
    if not egl:
        pytest.skip(f"EGL unavailable: {why} (the adapter is fitted on renders)")
    monkeypatch.setenv("BLENDBENCH_DEFINITION_DIR", str(tmp_path / "def"))
    pipe = Pipeline(str(found.path("landmarks")), TINY[1], box=(150, 40, 300, 220))
    assert resolve(pipe, "none") is None and pipe.definition_note
    pipe.definition = resolve(pipe, "auto", n=8)
    assert len(list((tmp_path / "def").glob("*.npz"))) == 1 and pipe.definition_note is None
    assert np.isfinite(pipe(load_image(photo)).landmarks).all()
    assert resolve(pipe, "auto").source == pipe.definition.source          # loaded, not fitted again
    cached = next((tmp_path / "def").glob("*.npz"))
    cached.write_bytes(b"damaged")
    assert resolve(pipe, "auto", n=8).source == pipe.definition.source and cached.stat().st_size > 100   # re-fitted
    assert resolve(Pipeline(*TINY), "auto") is None
    with pytest.raises(BadInput, match="no such file"):
        resolve(pipe, str(tmp_path / "nope.npz"))
