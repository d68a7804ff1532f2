"""Foundation: registration semantics, prior rules, determinism, MNE properties, data CLI."""
import numpy as np
import pytest
import torch

from models.face.checks import alignment_to_canonical
from models.face.data_engine import DataEngine
from models.face.face_model import face_model
from models.face.mne import check_landmarks, mne, per_sample
from models.errors import BadInput
from models.face.pairwise import frontal_pose
from models.face.prior import BlendshapePrior
from models.face.topology import blendshape_names, subset146

NAMES = blendshape_names()


def one_hot(name, value=1.0, n=1):
    c = torch.zeros(n, 52)
    c[:, NAMES.index(name)] = value
    return c


def frontal_pixels(coeffs, identity=None):
    eng = DataEngine()
    n = len(coeffs)
    identity = torch.zeros(n, 100) if identity is None else identity
    p = eng.face.landmarks(identity, coeffs)
    neutral = eng.face.landmarks(identity, torch.zeros(n, 52))
    rot, t = frontal_pose(eng, n, neutral)
    return eng.project(p, rot, t)[..., :2]


def lid_gap(x, up, lo):
    return float((x[:, up] - x[:, lo]).norm(dim=-1).mean())


def test_blink_left_closes_left_eye_only():
    x0 = frontal_pixels(torch.zeros(1, 52))
    x1 = frontal_pixels(one_hot("eyeBlinkLeft"))
    assert lid_gap(x1, 386, 374) < 0.30 * lid_gap(x0, 386, 374)
    assert lid_gap(x1, 159, 145) == pytest.approx(lid_gap(x0, 159, 145), rel=0.02)
    xr = frontal_pixels(one_hot("eyeBlinkRight"))
    assert lid_gap(xr, 159, 145) < 0.30 * lid_gap(x0, 159, 145)


def test_jaw_open_moves_lower_lip_not_upper():
    x0 = frontal_pixels(torch.zeros(1, 52))
    x1 = frontal_pixels(one_hot("jawOpen"))
    iod = float((x0[0, 263] - x0[0, 33]).norm())
    lower = [14, 17, 87, 317]
    upper = [13, 0, 82, 312]
    lower_move = float((x1[0, lower] - x0[0, lower])[:, 1].mean())      # image y grows downward
    assert lower_move > 0.1 * iod
    assert float((x1[0, upper] - x0[0, upper]).norm(dim=-1).max()) < 0.25 * lower_move


def test_gaze_out_left_moves_left_iris_outward_in_image():
    x0 = frontal_pixels(torch.zeros(1, 52))
    x1 = frontal_pixels(one_hot("eyeLookOutLeft"))
    # the subject's left is the image's right (+x); the right iris stays
    assert float(x1[0, 473, 0] - x0[0, 473, 0]) > 2.0
    assert float((x1[0, 468] - x0[0, 468]).norm()) < 1e-3
    xu = frontal_pixels(one_hot("eyeLookUpLeft"))
    assert float(xu[0, 473, 1] - x0[0, 473, 1]) < -2.0


def test_inner_lips_attach_to_their_lip():
    fm = face_model()
    verts = fm.lm_vertices
    assert len(set(verts[13]) & set(verts[14])) == 0   # 13 on the upper lip, 14 on the lower


def test_alignment_to_canonical_within_documented_bound():
    r = alignment_to_canonical()
    assert r["avg"] < 7.0 and r["eyes"] < 4.0 and r["lips"] < 7.0


@pytest.fixture(scope="module")
def prior_samples():
    return BlendshapePrior().sample(100_000, torch.Generator().manual_seed(123))


def test_teeth_smiles_are_training_only_and_bare_the_teeth(prior_samples):
    """``p_teeth`` replaces the mouth of that share of samples; at 0 (the default) the draws are the prior's own."""
    from models.face.prior import PriorConfig
    g = lambda: torch.Generator().manual_seed(123)  # noqa: E731
    assert torch.equal(BlendshapePrior(PriorConfig(p_teeth=0.0)).sample(100_000, g()), prior_samples)
    p = BlendshapePrior(PriorConfig(p_teeth=0.3))
    c = p.sample(20_000, g())
    smile = (c[:, p.idx["mouthUpperUpLeft"]] >= 0.4) & (c[:, p.idx["mouthSmileRight"]] >= 0.5)
    assert 0.27 < smile.float().mean() < 0.34
    p = BlendshapePrior(PriorConfig(p_teeth=1.0))
    c = p.sample(2_000, g())
    for name, lo, hi in (("mouthSmileLeft", 0.5, 1), ("mouthUpperUpRight", 0.4, 0.9), ("mouthLowerDownLeft", 0.3, 0.8),
                         ("jawOpen", 0, 0.15), ("mouthClose", 0, 0)):
        assert ((c[:, p.idx[name]] >= lo) & (c[:, p.idx[name]] <= hi)).all(), name
    assert torch.allclose(c[:, 0], 1 - c[:, 1:].max(1).values)


def test_prior_rules_hold(prior_samples):
    from models.face.prior import MOUTH_BASICS
    c = prior_samples
    i = {n: k for k, n in enumerate(NAMES)}
    assert c.min() >= 0 and c.max() <= 1
    assert (c[:, i["mouthClose"]] <= c[:, i["jawOpen"]] + 1e-7).all()
    for a, b in [("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")]:
        assert not ((c[:, i[a]] > 0) & (c[:, i[b]] > 0)).any()
    for s in ("Left", "Right"):
        wide = c[:, i["eyeWide" + s]] > 0
        assert not (wide & ((c[:, i["eyeBlink" + s]] > 0) | (c[:, i["eyeSquint" + s]] > 0))).any()
        assert not ((c[:, i["eyeLookIn" + s]] > 0) & (c[:, i["eyeLookOut" + s]] > 0)).any()
        assert not ((c[:, i["eyeLookUp" + s]] > 0) & (c[:, i["eyeLookDown" + s]] > 0)).any()
        assert not ((c[:, i["browDown" + s]] > 0) & (c[:, i["browOuterUp" + s]] > 0)).any()
    # at most 4 basic mouth expressions at once (an L/R pair or an alternative group counts once)
    groups = []
    for alts in MOUTH_BASICS:
        # jawOpen belongs to its own group; the mouthClose group's jawOpen is its prerequisite
        names = {n for alt in alts for n in alt if n != "jawOpen" or alts == [["jawOpen"]]}
        cols = [i[n[:-1] + s] for n in names for s in ("Left", "Right")] if any(n.endswith("*") for n in names) \
            else [i[n] for n in names]
        active = (c[:, cols] > 0).any(1)
        if alts == [["jawOpen"]]:   # an open jaw that only carries mouthClose belongs to that group
            active &= c[:, i["mouthClose"]] == 0
        groups.append(active)
    n_active = torch.stack(groups, 1).sum(1)
    assert n_active.max() <= 4
    assert (c[:, 0] == 1 - c[:, 1:].max(1).values).all()
    assert 0.03 < float((c[:, 1:].max(1).values == 0).float().mean()) < 0.08   # exactly neutral share


def test_prior_histogram_written(prior_samples, tmp_path):
    from models.face.figures import write_prior_histogram
    out = write_prior_histogram(prior_samples, tmp_path / "hist.png")
    assert out.stat().st_size > 10_000


def test_same_seed_same_data_different_seed_differs():
    eng = DataEngine()
    a = eng.sample(256, torch.Generator().manual_seed(7), full=True)
    b = eng.sample(256, torch.Generator().manual_seed(7), full=True)
    c = eng.sample(256, torch.Generator().manual_seed(8), full=True)
    assert torch.equal(a.landmarks478, b.landmarks478) and torch.equal(a.coeffs, b.coeffs)
    assert not torch.equal(a.landmarks146, c.landmarks146)


def test_landmarks_in_crop_and_subset_consistent():
    eng = DataEngine()
    b = eng.sample(2000, torch.Generator().manual_seed(1), full=True)
    assert torch.equal(b.landmarks146, b.landmarks478[:, subset146(), :2])
    assert b.landmarks146.min() > 0 and b.landmarks146.max() < 256
    iod = (b.landmarks146[:, 77] - b.landmarks146[:, 12]).norm(dim=-1)
    assert iod.min() > 30 and iod.max() < 110


def test_mne_properties():
    g = torch.Generator().manual_seed(0)
    t = DataEngine().sample(16, g).landmarks146
    assert mne(t, t)["avg"] == 0
    p = t + torch.randn(t.shape, generator=g)
    base = mne(p, t)
    moved = mne(p * 3 + 17, t * 3 + 17)
    for k in base:
        assert moved[k] == pytest.approx(base[k], rel=1e-4)


def test_mne_hand_computed():
    t = torch.zeros(1, 146, 2)
    t[0, :, 0] = torch.arange(146.0)
    t[0, 77] = torch.tensor([10.0, 0.0])   # 263, subject's left outer corner
    t[0, 12] = torch.tensor([0.0, 0.0])    # 33
    p = t.clone()
    p[0, 0, 1] += 5.0                      # one point off by 5 px, IOD 10 px -> 50 % at that point
    assert mne(p, t)["avg"] == pytest.approx(50.0 / 146, rel=1e-5)


def test_mne_rejects_bad_input():
    with pytest.raises(BadInput, match="NaN"):
        check_landmarks(np.full((2, 146, 2), np.nan), k=146)
    with pytest.raises(BadInput, match="shape"):
        check_landmarks(np.zeros((2, 140, 2)), k=146)
    with pytest.raises(BadInput, match="differ"):
        per_sample(torch.zeros(2, 146, 2), torch.zeros(3, 146, 2))


def test_pairwise_row_scale():
    from models.face.pairwise import pairwise_difference
    r = pairwise_difference()
    assert 1.0 < r["avg"] < 8.45 and r["lips"] > r["eyes"] > 0.3
