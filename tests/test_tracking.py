"""Tracked crops: the similarity that levels the eyes and centres/scales the face; the two-pass pipeline."""
import numpy as np
import pytest

from harness.pipeline import Pipeline, TrackedCrop
from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, canonical_mesh
from models.landmarks.tracking import TRACK_RADIUS, align_matrix, invert, jittered_align_matrix, map_points, two_pass

TINY = ("landmarks-tiny", "blendshapes-tiny")


def face(roll_deg=20.0, scale=3.0, centre=(300.0, 200.0)):
    """(478, 3) canonical-mesh points posed in image pixels: rolled, scaled, shifted (y down)."""
    v, _ = canonical_mesh()
    a = np.radians(roll_deg)
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    xy = (v[:, :2] * [1, -1]) @ r.T * scale + centre
    return np.hstack([xy, v[:, 2:] * scale]).astype(np.float32)


def test_align_levels_eyes_centres_and_scales():
    lm = face()
    out = map_points(lm, align_matrix(lm))
    e = out[LEFT_EYE_OUTER, :2] - out[RIGHT_EYE_OUTER, :2]
    assert abs(np.degrees(np.arctan2(e[1], e[0]))) < 1e-3 and e[0] > 0
    c = out[:, :2].mean(0)
    assert np.allclose(c, 128.0, atol=1e-3)
    assert np.sqrt(((out[:, :2] - c) ** 2).sum(1).mean()) == pytest.approx(TRACK_RADIUS, rel=1e-4)
    assert np.allclose(map_points(out, invert(align_matrix(lm))), lm, atol=1e-3)


def test_jitter_perturbs_within_its_spread():
    lm = face()
    rng = np.random.default_rng(0)
    cs = np.array([map_points(lm, jittered_align_matrix(lm, rng))[:, :2].mean(0) for _ in range(200)])
    assert 0.5 < cs.std(0).mean() < 3.0 and np.abs(cs.mean(0) - 128).max() < 0.5


def test_degenerate_landmarks_are_refused():
    with pytest.raises(ValueError):
        align_matrix(np.full((478, 3), 5.0))
    bad = face()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError):
        align_matrix(bad)


def test_tracked_crop_maps_back_to_image_pixels():
    ys, xs = np.mgrid[0:400, 0:600]
    blob = np.exp(-((xs + 0.5 - 310.0) ** 2 + (ys + 0.5 - 190.0) ** 2) / (2 * 6.0 ** 2))
    img = np.repeat((255 * blob)[..., None], 3, -1).astype(np.uint8)
    crop = TrackedCrop.from_landmarks(face())
    c = crop.apply(img)[..., 0].astype(float)
    cy, cx = np.mgrid[0:256, 0:256]
    centre = np.array([[(c * cx).sum() / c.sum() + 0.5, (c * cy).sum() / c.sum() + 0.5, 0.0]])
    assert np.abs(crop.to_image(centre)[0, :2] - (310.0, 190.0)).max() < 0.3
    assert crop.corners().shape == (4, 2) and "roll=" in crop.describe()


def test_two_pass_on_an_equivariant_predictor():
    """A predictor that finds two colour-coded eye-corner blobs in its crop and poses the face on them
    (exact up to resampling): the second pass, on the rotated and zoomed tracked crop, mapped back, must
    land on the first pass's points."""
    truth = face(roll_deg=15.0, scale=1.2, centre=(120.0, 135.0))
    ys, xs = np.mgrid[0:256, 0:256] + 0.5
    img = np.zeros((256, 256, 3), np.float32)
    for ch, k in ((0, LEFT_EYE_OUTER), (1, RIGHT_EYE_OUTER)):
        x, y = truth[k, :2]
        img[..., ch] = np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * 3.0 ** 2))

    def predict(images):
        out = []
        for im in images:
            p = [np.array([(im[..., ch] * xs).sum(), (im[..., ch] * ys).sum()]) / im[..., ch].sum() for ch in (0, 1)]
            src = truth[[LEFT_EYE_OUTER, RIGHT_EYE_OUTER], :2].astype(np.float64)
            zs, zd = complex(*(src[0] - src[1])), complex(*(p[0] - p[1]))
            k = zd / zs                                    # rotation + scale as one complex number
            z = (truth[:, 0] - src[1, 0]) + 1j * (truth[:, 1] - src[1, 1])
            w = k * z + complex(*p[1])
            out.append(np.stack([w.real, w.imag, truth[:, 2] * abs(k)], 1).astype(np.float32))
        return np.stack(out)

    second, first = two_pass(predict, img[None])
    assert np.abs(first[0, :, :2] - truth[:, :2]).max() < 0.05
    assert np.abs(second[0, :, :2] - first[0, :, :2]).max() < 0.3


def test_pipeline_second_pass_uses_the_tracked_crop(monkeypatch):
    import skimage.data
    pipe = Pipeline(*TINY, mirror=False)
    seen = []

    def stage(x):
        seen.append(x)
        return [face(roll_deg=10.0, scale=1.0, centre=(128.0, 128.0))[None]]

    monkeypatch.setattr(pipe, "landmark_stage", stage)
    res = pipe(skimage.data.astronaut())
    assert res.passes == 2 and isinstance(res.crop, TrackedCrop) and len(seen) == 2
    assert "landmarks_tracked" in res.ms
    seen.clear()
    mirrored = Pipeline(*TINY)                    # the default: the tracked crop's pass also on its mirror image
    monkeypatch.setattr(mirrored, "landmark_stage", stage)
    assert mirrored(skimage.data.astronaut()).passes == 2 and len(seen) == 3
    assert np.array_equal(seen[2], seen[1][:, :, ::-1])      # the box crop once, then the tracked crop and its mirror
    one = Pipeline(*TINY, passes=1)
    monkeypatch.setattr(one, "landmark_stage", stage)
    assert one(skimage.data.astronaut()).passes == 1


def test_pipeline_falls_back_to_one_pass_on_degenerate_landmarks():
    import skimage.data
    res = Pipeline(*TINY)(skimage.data.astronaut())     # the tiny random model puts every point at one place
    assert res.passes == 1 and np.isfinite(res.landmarks).all()


def test_blendshape_input_is_upright_and_crop_sized():
    from harness.pipeline import upright_points
    lm = face(roll_deg=25.0, scale=12.0, centre=(2500.0, 1800.0))     # a big photo
    crop = TrackedCrop.from_landmarks(lm)
    pts = upright_points(lm, crop)[0]
    assert np.abs(pts.mean(0) - 128).max() < 1e-2 and pts.max() < 256 and pts.min() > 0
    e = pts[LEFT_EYE_OUTER] - pts[RIGHT_EYE_OUTER]
    assert np.degrees(np.arctan2(e[1], e[0])) == pytest.approx(np.degrees(np.arctan2(*(lm[LEFT_EYE_OUTER, 1::-1] - lm[RIGHT_EYE_OUTER, 1::-1]))), abs=1e-3)
