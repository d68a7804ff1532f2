"""Realism factors of the renders: each switch does its one thing, and off means the old renders."""
import numpy as np
import pytest

from models.landmarks.renderer import egl_available

ok, why = egl_available()
needs_egl = pytest.mark.skipif(not ok, reason=f"EGL unavailable: {why}")


def test_presets_and_factor_switches():
    from models.errors import BadInput
    from models.landmarks.appearance import LookConfig
    assert LookConfig.preset("plain") == LookConfig()
    real = LookConfig.preset("real")
    assert real.texture_p > 0 and real.glasses_p > 0 and real.lowres_p > 0 and real.extra_backgrounds
    only = LookConfig.preset("real", "texture")
    assert only.texture_p > 0 and only.glasses_p == 0 and only.lowres_p == 0 and not only.extra_backgrounds
    with pytest.raises(BadInput):
        LookConfig.preset("real", "texture,hats")
    assert LookConfig.preset("real", "shadows").shadow_p > 0 and LookConfig().shadow_p == 0
    with pytest.raises(BadInput):
        LookConfig.preset("photoreal")


def test_default_look_draws_no_new_random_numbers():
    """The held-out sets and old shards depend on the default look's random stream staying as it was."""
    from models.landmarks.appearance import sample_appearance
    from models.landmarks.renderer import head_mesh
    mesh = head_mesh()
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    look = sample_appearance(mesh, a)
    assert look.texture is None and not look.fill_color.any()
    from models.landmarks.appearance import LookConfig
    sample_appearance(mesh, b, cfg=LookConfig.preset("real", "crop_out"))   # a box-crop-only factor
    assert a.uniform() == b.uniform()


def test_texture_map_darkens_brows_and_tints_lips():
    from models.landmarks.texture import BROWS, LIPS_OUTER, MAP_H, _px, sample_texture
    t = sample_texture(np.random.default_rng(0), np.array([0.1, 0.07, 0.05])).astype(np.float32)
    assert t.shape == (MAP_H, 2 * MAP_H, 3)
    assert abs(np.median(t[:, MAP_H:]) - 128) < 6                 # the back of the head stays near x1
    brow = np.round(_px(BROWS[0])).astype(int)
    assert t[brow[:, 1], brow[:, 0]].mean() < 110
    lip = np.round(_px(LIPS_OUTER).mean(0)).astype(int)
    mouth = t[lip[1] - 12:lip[1] + 12, lip[0] - 40:lip[0] + 40]
    assert (mouth[..., 0] - mouth[..., 1]).max() > 10              # redder than skin somewhere on the lips


def test_glasses_and_occluders_stay_on_the_face():
    from models.face.data_engine import shared_engine
    import torch
    from models.landmarks.occluders import draw_glasses, draw_occluder
    lm = shared_engine().sample(1, torch.Generator().manual_seed(3), full=True).landmarks478[0].numpy()
    img = np.full((256, 256, 3), 128, np.uint8)
    g = draw_glasses(img, lm, np.random.default_rng(1))
    changed = np.argwhere((g != img).any(-1))
    eyes = lm[[33, 263], :2]
    assert len(changed) > 200
    d = np.linalg.norm(changed[:, ::-1][:, None] - eyes[None], axis=-1).min(1)
    iod = np.linalg.norm(eyes[0] - eyes[1])
    assert np.median(d) < 0.6 * iod                                 # mostly around the eyes
    o = draw_occluder(img, lm, np.random.default_rng(2))
    assert (o != img).any()


def test_hair_and_hats_cover_the_head_not_the_face():
    from models.face.data_engine import shared_engine
    import torch
    from models.landmarks.hair import FACE_OVAL, draw_hair, draw_hat
    lm = shared_engine().sample(1, torch.Generator().manual_seed(3), full=True).landmarks478[0].numpy()
    img = np.full((256, 256, 3), 128, np.uint8)
    nose = np.round(lm[[1], :2]).astype(int)
    for seed in range(6):
        for draw in (draw_hair, draw_hat):
            out = draw(img, lm, np.random.default_rng(seed))
            changed = (out != img).any(-1)
            assert changed.sum() > 300                                   # something was drawn
            assert not changed[nose[0, 1], nose[0, 0]]                   # never over the nose tip
    hats = [(draw_hat(img, lm, np.random.default_rng(s)) != img).any(-1) for s in range(6)]
    above = np.round(lm[10, :2] + (lm[10, :2] - lm[152, :2]) * 0.15).astype(int)   # above the forehead
    assert all(h[above[1], above[0]] for h in hats)
    assert len(set(FACE_OVAL)) == 36


def test_look_check_counts_only_what_rendering_depends_on():
    from models.landmarks.appearance import LookConfig
    from models.landmarks.train import stored_render_key
    plain = LookConfig().render_key()
    for f in ("hair", "occluders", "camera", "crop_out"):         # drawn per batch: plain shards serve them
        assert stored_render_key(repr(LookConfig.preset("real", f))) == plain
    assert stored_render_key(repr(LookConfig.preset("real", "texture"))) != plain
    old = "LookConfig(p_image_background=0.45, p_gradient=0.25, blur_p=0.4)"    # a shard's look before a field existed
    assert stored_render_key(old) == plain
    assert LookConfig.preset("real", "hair").overlays and not LookConfig.preset("real", "texture").overlays


def test_camera_factors():
    from models.landmarks.appearance import LookConfig, degrade, jitter_matrix
    rng = np.random.default_rng(0)
    img = (rng.uniform(0, 255, (256, 256, 3))).astype(np.uint8)
    quiet = LookConfig(blur_p=0, noise_p=0, jpeg_p=0, color_p=0, gray_p=0)
    low = degrade(img, np.random.default_rng(1), LookConfig(**{**quiet.__dict__, "lowres_p": 1.0}), iod=80.0)
    hf = lambda x: np.abs(np.diff(x.astype(np.float32), axis=1)).mean()  # noqa: E731
    assert hf(low) < 0.5 * hf(img)
    same = degrade(img, np.random.default_rng(1), LookConfig(**{**quiet.__dict__, "lowres_p": 1.0}))   # no IOD: no-op
    assert (same == img).all()
    mb = degrade(img, np.random.default_rng(1), LookConfig(**{**quiet.__dict__, "motion_blur_p": 1.0}))
    assert hf(mb) < hf(img)
    m = jitter_matrix(np.random.default_rng(2), 256, LookConfig(crop_out_p=1.0))
    assert np.hypot(*(m[:, 2] - 128 * (1 - m[0, 0]))) > 0.19 * 256   # the face centre moves > 19 % of the crop


def test_backgrounds_from_packages_and_clutter():
    from models.landmarks.appearance import LookConfig, background_bank, sample_background
    assert len(background_bank(True)) > len(background_bank(False))
    bg = sample_background(np.random.default_rng(0), 256, LookConfig.preset("real", "background"))
    assert bg.shape == (256, 256, 3) and bg.dtype == np.uint8


def test_validation_split_is_not_the_test_split():
    from models.landmarks.task import EVAL_SEED_OFFSET, VAL_SEED_OFFSET
    from models.landmarks.train import SHARD_SEED_STRIDE
    assert VAL_SEED_OFFSET != EVAL_SEED_OFFSET and min(VAL_SEED_OFFSET, EVAL_SEED_OFFSET) > 120 * SHARD_SEED_STRIDE


@needs_egl
def test_texture_and_fill_light_change_only_the_skin():
    import torch
    from models.face.data_engine import shared_engine
    from models.landmarks.renderer import Renderer, plain_appearance
    from models.landmarks.texture import sample_texture
    b = shared_engine().sample(1, torch.Generator().manual_seed(0), full=True)
    with Renderer() as r:
        look = plain_appearance(r.mesh)
        base = r.render_rgba(b.identity[0], b.coeffs[0], b.rotation[0], b.translation[0], look)
        look.texture = sample_texture(np.random.default_rng(0), np.array([0.1, 0.07, 0.05]))
        tex = r.render_rgba(b.identity[0], b.coeffs[0], b.rotation[0], b.translation[0], look)
        look.texture, look.fill_color, look.fill_dir = None, np.array([0.0, 0.0, 0.6]), np.array([1.0, 0.0, 0.3])
        fill = r.render_rgba(b.identity[0], b.coeffs[0], b.rotation[0], b.translation[0], look)
    assert (tex[..., 3] == base[..., 3]).all()                            # same coverage
    diff = np.abs(tex[..., :3].astype(int) - base[..., :3]).sum(-1)
    assert (diff > 30).mean() > 0.002 and (diff[base[..., 3] == 0] == 0).all()
    assert fill[..., 2].astype(int).sum() > base[..., 2].astype(int).sum()   # a blue fill adds blue


@needs_egl
def test_real_look_shards_refuse_a_plain_cache(tmp_path):
    from models.errors import BadInput
    from models.landmarks.train import LandmarkTrainConfig, ShardCache, ensure_shards
    cfg = LandmarkTrainConfig(shards=2, shard_size=2, data_dir=str(tmp_path), look="real", wide_poses=True)
    paths = ensure_shards(cfg, log=lambda *_: None)
    x, y = ShardCache(paths).batch(4, np.random.default_rng(0), cfg.look_config(), p_tracked=0.5)
    assert x.shape == (4, 256, 256, 3) and np.isfinite(y.numpy()).all()
    with pytest.raises(BadInput, match="another look"):
        ensure_shards(LandmarkTrainConfig(shards=2, shard_size=2, data_dir=str(tmp_path)), log=lambda *_: None)


@needs_egl
def test_live_shards_and_init_from_weights(tmp_path):
    """Training on the shards present, taking in new ones at checkpoints, from given weights."""
    import torch
    from tiny_models import TINY_LANDMARKS as TINY
    from models.landmarks.network import LandmarkNet
    from models.landmarks.train import LandmarkTrainConfig, render_shard, shard_path, train
    cfg = LandmarkTrainConfig(model=TINY, steps=4, batch=2, warmup=1, shards=2, shard_size=2, eval_every=1, eval_n=2,
                              ckpt_every=2, data_dir=str(tmp_path / "s"), live_shards=True,
                              init=str(tmp_path / "w.pt"))
    torch.manual_seed(0)
    torch.save({"model": LandmarkNet(TINY).state_dict()}, tmp_path / "w.pt")
    render_shard(shard_path(tmp_path / "s", 0), 0, 2, 0)
    logs = []

    def log(m):          # another process would render the next shard while training runs
        logs.append(m)
        if m.startswith("step 1:"):
            render_shard(shard_path(tmp_path / "s", 1), 1, 2, 0)
    res = train(cfg, tmp_path / "c.ckpt", progress=False, log=log)
    assert res["step"] == 4 and any("started from the weights" in m for m in logs)
    assert any("step 2: +1 shard(s), 2 in all" in m for m in logs), logs


@needs_egl
def test_shards_record_their_teeth_smiles(tmp_path):
    """A shard drawn with ``p_teeth`` is refused by a run that asks for another share (and the default's)."""
    from models.errors import BadInput
    from models.landmarks.train import LandmarkTrainConfig, ensure_look, render_shard, shard_path
    p = render_shard(shard_path(tmp_path, 0), 0, 2, 0, p_teeth=0.5)
    ensure_look([p], LandmarkTrainConfig(p_teeth=0.5))
    with pytest.raises(BadInput, match="p_teeth 0.5 \\(wanted 0.0\\)"):
        ensure_look([p], LandmarkTrainConfig())


def _one_head():
    """A data-engine sample (its 478 landmarks sit on its render) and the renderer's pose arguments for it."""
    import torch
    from models.face.data_engine import shared_engine
    b = shared_engine().sample(1, torch.Generator().manual_seed(0), full=True)
    return b, (b.identity[0], b.coeffs[0], b.rotation[0], b.translation[0])


@needs_egl
def test_shadows_only_darken_and_fall_where_the_head_hides_the_light():
    from models.landmarks.renderer import Renderer, plain_appearance
    b, args = _one_head()
    with Renderer() as r:
        look = plain_appearance(r.mesh)
        assert not look.shadowed
        look.light_dir = np.array([0.3, 1.2, 0.6]) / np.linalg.norm([0.3, 1.2, 0.6])   # from above: nose, chin cast
        base = r.render_rgba(*args, look).astype(int)
        look.shadow = 1.0
        cast = r.render_rgba(*args, look).astype(int)
        look.shadow, look.occlusion = 0.0, 1.0
        occl = r.render_rgba(*args, look).astype(int)
        pc = r.camera_vertices(*args)
        from models.landmarks.shadows import Shadows
        ao = Shadows(r).vertex_occlusion(pc, r.normals(pc))
    assert (cast[..., 3] == base[..., 3]).all() and (occl[..., 3] == base[..., 3]).all()
    for img in (cast, occl):
        d = img[..., :3].sum(-1) - base[..., :3].sum(-1)
        # darker in places; brighter nowhere but a few pixels where lips and the mouth's inside are at equal
        # depth (a second shader may resolve that tie the other way)
        assert (d > 3).mean() < 0.001 and (d < -30).mean() > 0.005
    assert 0 <= ao.min() and ao.max() <= 1
    from models.landmarks.renderer import SOCKET
    assert ao[r.mesh.labels == SOCKET].mean() < ao[:11248].mean()   # the eye sockets see less of the sky


@needs_egl
def test_eyelashes_darken_the_lid_margins_only():
    from models.landmarks.appearance import LookConfig, sample_appearance
    from models.landmarks.renderer import Renderer, plain_appearance
    b, args = _one_head()
    with Renderer() as r:
        look = plain_appearance(r.mesh)
        base = r.render_rgba(*args, look).astype(int)
        look.lashes = np.array([0.03, 0.02, 0.02])
        lash = r.render_rgba(*args, look).astype(int)
        assert sample_appearance(r.mesh, np.random.default_rng(1), cfg=LookConfig.preset("real", "lashes")).lashes is not None
    d = lash[..., :3].sum(-1) - base[..., :3].sum(-1)
    ys, xs = np.nonzero(d < -30)
    eyes = b.landmarks478[0, [33, 133, 362, 263, 159, 145, 386, 374], :2].numpy()
    near = np.min(np.hypot(xs[:, None] - eyes[None, :, 0], ys[:, None] - eyes[None, :, 1]), 1)
    iod = float(np.linalg.norm(eyes[0] - eyes[3]))
    assert len(ys) > 30 and (near < 0.25 * iod).mean() > 0.95      # darker at the eyes, nowhere else
    assert (lash[..., 3] >= base[..., 3]).all()
