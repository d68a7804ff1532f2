"""Renderer: the data engine's landmarks land on the rendered face; the pupil is where the iris landmark is."""
import numpy as np
import pytest
import torch

from models.renderer import egl_available

ok, why = egl_available()
pytestmark = pytest.mark.skipif(not ok, reason=f"EGL unavailable: {why}")


@pytest.fixture(scope="module")
def scene():
    from models.data_engine import DataEngine
    from models.renderer import Renderer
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
    from models.renderer import plain_appearance
    _, b, r = scene
    for i in range(3):
        rgba = r.render_rgba(b.identity[i], b.coeffs[i], b.rotation[i], b.translation[i], plain_appearance(r.mesh))
        lm = b.landmarks478[i].numpy()
        x, y = np.clip(lm[:, 0].astype(int), 0, 255), np.clip(lm[:, 1].astype(int), 0, 255)
        covered = rgba[y, x, 3] > 0
        assert covered.mean() > 0.99, f"sample {i}: {np.flatnonzero(~covered)} off the face"


def test_iris_centre_darker_than_sclera():
    from models.data_engine import DataEngine
    from models.renderer import Appearance, Renderer, plain_appearance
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
        for corner in (outer, inner):
            sx, sy = 0.35 * px[corner, :2] + 0.65 * px[centre, :2]
            sclera.append(img[int(sy), int(sx)])
        assert iris < min(sclera) - 40, (centre, iris, sclera)
