"""Renderer: the data engine's landmarks land on the rendered face; the pupil is where the iris landmark is."""
import numpy as np
import pytest
import torch

from models.landmarks.renderer import egl_available

ok, why = egl_available()
pytestmark = pytest.mark.skipif(not ok, reason=f"EGL unavailable: {why}")


@pytest.fixture(scope="module")
def scene():
    from models.face.data_engine import DataEngine
    from models.landmarks.renderer import Renderer
    eng = DataEngine()
    g = torch.Generator().manual_seed(5)
    b = eng.sample(6, g, full=True)
    with Renderer() as r:
        yield eng, b, r


def test_shape_dtype_and_background(scene):
    _, b, r = scene
    img = r.render(b.identity[0], b.coeffs[0], b.rotation[0], b.translation[0])
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert (img[0, 0] == 128).all()                    # default grey background in the corner


def test_landmarks_land_on_the_face(scene):
    from models.landmarks.renderer import plain_appearance
    _, b, r = scene
    for i in range(3):
        rgba = r.render_rgba(b.identity[i], b.coeffs[i], b.rotation[i], b.translation[i], plain_appearance(r.mesh))
        lm = b.landmarks478[i].numpy()
        x, y = np.clip(lm[:, 0].astype(int), 0, 255), np.clip(lm[:, 1].astype(int), 0, 255)
        covered = rgba[y, x, 3] > 0
        assert covered.mean() > 0.99, f"sample {i}: {np.flatnonzero(~covered)} off the face"


def test_iris_centre_darker_than_sclera():
    from models.face.data_engine import DataEngine
    from models.landmarks.renderer import Appearance, Renderer, plain_appearance
    eng = DataEngine()
    n = 1
    coeffs = torch.zeros(n, 52)
    g = torch.Generator().manual_seed(1)
    identity = torch.randn(n, 100, generator=g)
    p_head = eng.face.landmarks(identity, coeffs)
    rot = torch.eye(3)[None]
    t = torch.tensor([[0.0, 0.0, -55.0]]) - p_head.mean(1)
    px = eng.project(p_head, rot, t)[0].numpy()
    with Renderer() as r:
        base = plain_appearance(r.mesh)
        side_light = Appearance(base.albedo, base.specular * 0, light_dir=np.array([0.0, 0.0, 1.0]))
        img = r.render(identity[0], coeffs[0], rot[0], t[0], side_light).astype(float).mean(-1)
    for centre, outer, inner in ((468, 33, 133), (473, 263, 362)):
        cx, cy = px[centre, :2]
        iris = img[int(cy) - 1:int(cy) + 2, int(cx) - 1:int(cx) + 2].mean()
        sclera = []
        for corner in (outer, inner):   # the brightest pixel between the iris and the eye corner
            pts = [a * px[corner, :2] + (1 - a) * px[centre, :2] for a in np.linspace(0.4, 0.8, 9)]
            sclera.append(max(img[int(y), int(x)] for x, y in pts))
        assert iris < min(sclera) - 40, (centre, iris, sclera)


def test_crop_jitter_moves_landmarks_with_the_image():
    from models.landmarks.appearance import jitter_matrix
    from models.landmarks.tracking import warp
    rng = np.random.default_rng(0)
    for _ in range(5):
        ys, xs = np.mgrid[0:256, 0:256]
        blob = 255 * np.exp(-((xs + 0.5 - 150.5) ** 2 + (ys + 0.5 - 100.5) ** 2) / (2 * 3.0 ** 2))
        img = np.repeat(blob[..., None], 3, -1).astype(np.uint8)   # centred on (150.5, 100.5)
        m = jitter_matrix(rng, 256)
        out, lm = warp(img, np.array([[150.5, 100.5, 10.0]], np.float32), m)
        g = out[..., 0].astype(float)
        centre = np.array([(g * xs).sum() / g.sum() + 0.5, (g * ys).sum() / g.sum() + 0.5])
        assert np.abs(centre - lm[0, :2]).max() < 0.05
        assert lm[0, 2] == pytest.approx(10.0 * m[0, 0])


def test_random_looks_render(scene):
    from models.landmarks.appearance import render_samples
    _, b, r = scene
    imgs, lms = render_samples(r, b, np.random.default_rng(0))
    assert imgs.shape == (len(b), 256, 256, 3) and imgs.dtype == np.uint8
    assert lms.shape == (len(b), 478, 3) and np.isfinite(lms).all()
    assert imgs.reshape(len(b), -1).std(1).min() > 5


def test_render_sets_use_the_renderer_they_are_given(scene):
    """No hidden singleton: a caller's renderer does the rendering; the default is only the fallback."""
    from models.landmarks import task
    _, _, r = scene

    class Counting:
        def __init__(self, inner):
            self.inner, self.calls = inner, 0

        def __getattr__(self, name):
            self.calls += 1
            return getattr(self.inner, name)

    mine = Counting(r)
    es = task.make_eval_set(2, 3, noisy=False, renderer=mine)
    assert mine.calls > 0 and es.inputs["image"].shape == (2, 256, 256, 3)
    ref = task.make_eval_set(2, 3, noisy=False)                  # the default renderer: the same renders
    assert np.array_equal(es.inputs["image"], ref.inputs["image"])


def test_a_context_made_elsewhere_does_not_take_the_renderers_draws(scene):
    """egl_available() (and any other standalone context) makes its own context current; the renderer's next
    image must still be its own."""
    _, b, r = scene
    before = r.render(b.identity[0], b.coeffs[0], b.rotation[0], b.translation[0])
    assert egl_available()[0]
    after = r.render(b.identity[0], b.coeffs[0], b.rotation[0], b.translation[0])
    assert np.array_equal(before, after)
