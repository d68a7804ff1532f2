"""Domain randomization for rendered faces: looks, light, backgrounds, camera artefacts, crop jitter.

Per sample (each data-engine sample is its own identity):
- skin albedo: a tone on a light-to-dark skin line (hue jitter), per-vertex
  variation (a few random low-frequency cosines over the neutral head), redder
  lips, darker brows of random strength, and (75 %) hair on the scalp with a
  random hairline and colour;
- iris colour from a brown/hazel/green/blue/grey palette, jittered;
- one directional light from the camera's hemisphere, random colour
  temperature, intensity and ambient; random specular strength and shininess;
- background: linear gradient, smoothed coloured noise, a flat colour, or a
  crop of one of scikit-image's bundled pictures (no faces among them: the
  astronaut and camera-man are kept out, the astronaut is our real-photo test);
- after rendering: Gaussian blur, sensor noise, brightness/contrast/gamma,
  rare grayscale, JPEG re-encoding;
- crop jitter: a similarity warp (shift, scale, as a face detector's box gives)
  applied to the image and, identically, to the landmarks (x, y and z scale).

Realism factors for real photos, each behind a ``LookConfig`` switch that is off by
default (the default config draws exactly the random numbers it always did, so the held-out sets
and the old shards are unchanged; ``LookConfig.preset("real")`` turns them all on):
``texture_p`` (UV detail maps, ``models.landmarks.texture``), ``fill_light_p`` (a second, coloured
light), ``side_light_p`` (hard side light: the key light from the side, little ambient),
``extra_backgrounds`` (matplotlib's and more of scikit-image's non-face pictures) and ``clutter_p``
(shapes and text over the background), ``glasses_p`` / ``occluder_p`` (``models.landmarks.occluders``,
drawn on the fly in training), ``hair_p`` / ``hat_p`` (``models.landmarks.hair``, on the fly too),
``lowres_p`` (down to an IOD of 30-60 px and back), ``motion_blur_p``, ``gray_p``, ``crop_out_p`` (box
crops shifted so part of the face leaves the crop), ``shadow_p`` (the key light casts shadows and an
environment light is occluded, ``models.landmarks.renderer``; 40 % of those with the key light from above),
``lash_p`` (ICT's eyelash strips, semi-transparent, fading to the tips).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from models.face.face_model import face_model
from models.landmarks.renderer import (GUMS, PART_SPECULAR, SKIN, Appearance, HeadMesh, base_albedo)
from models.face.topology import connections
from models.landmarks.tracking import warp

SKIN_LIGHT = np.array([0.95, 0.78, 0.67])
SKIN_DARK = np.array([0.28, 0.17, 0.11])
IRIS_PALETTE = np.array([[0.30, 0.18, 0.08], [0.42, 0.30, 0.14], [0.35, 0.42, 0.22],
                         [0.30, 0.45, 0.62], [0.45, 0.50, 0.52], [0.15, 0.09, 0.05]])
HAIR_PALETTE = np.array([[0.05, 0.04, 0.03], [0.14, 0.09, 0.05], [0.30, 0.19, 0.10], [0.62, 0.50, 0.32],
                         [0.50, 0.50, 0.50], [0.45, 0.20, 0.08]])
HAIR_P = 0.75
BACKGROUND_IMAGES = ("coffee", "chelsea", "rocket", "coins", "moon", "page", "text", "hubble_deep_field",
                     "immunohistochemistry", "brick", "grass", "gravel", "retina", "colorwheel", "cell", "clock")
# more pictures without faces shipped inside installed packages: (package, file under its data folder)
EXTRA_BACKGROUND_FILES = (("skimage", "data/motorcycle_left.png"), ("skimage", "data/chessboard_RGB.png"),
                          ("skimage", "data/color.png"), ("skimage", "data/clock_motion.png"),
                          ("skimage", "data/logo.png"), ("skimage", "data/microaneurysms.png"),
                          ("skimage", "data/horse.png"),
                          ("matplotlib", "mpl-data/sample_data/Minduka_Present_Blue_Pack.png"),
                          ("matplotlib", "mpl-data/sample_data/logo2.png"))


@dataclass
class LookConfig:
    p_image_background: float = 0.45
    p_gradient: float = 0.25
    p_noise_background: float = 0.2          # the rest: flat colour
    blur_p: float = 0.4
    blur_sigma: float = 1.2
    noise_p: float = 0.5
    noise_sigma: float = 8.0                 # grey levels
    jpeg_p: float = 0.5
    jpeg_quality: tuple[int, int] = (30, 95)
    color_p: float = 0.6                     # brightness / contrast / gamma jitter
    gray_p: float = 0.05
    jitter_shift_px: float = 10.0
    jitter_scale: tuple[float, float] = (0.9, 1.1)
    # realism factors: all off by default
    texture_p: float = 0.0
    fill_light_p: float = 0.0
    side_light_p: float = 0.0
    extra_backgrounds: bool = False
    clutter_p: float = 0.0
    glasses_p: float = 0.0
    occluder_p: float = 0.0
    hair_p: float = 0.0
    hat_p: float = 0.0
    lowres_p: float = 0.0
    lowres_iod: tuple[float, float] = (30.0, 60.0)
    motion_blur_p: float = 0.0
    crop_out_p: float = 0.0
    shadow_p: float = 0.0                    # cast shadows + environment occlusion (renderer), often a top light
    lash_p: float = 0.0                      # eyelashes (ICT's lash strips, semi-transparent)

    FACTORS = ("texture", "light", "background", "occluders", "hair", "camera", "crop_out", "shadows", "lashes")
    # the fields the renderer's random stream depends on (the rest are drawn per training batch): shards
    # rendered with equal values of these are the same shards whatever the other fields say
    RENDER_FIELDS = ("p_image_background", "p_gradient", "p_noise_background", "texture_p", "fill_light_p",
                     "side_light_p", "extra_backgrounds", "clutter_p", "shadow_p", "lash_p")

    @property
    def overlays(self) -> bool:
        """Whether hair, hats, glasses or occluders are drawn over the renders (after rendering)."""
        return max(self.glasses_p, self.occluder_p, self.hair_p, self.hat_p) > 0

    def render_key(self) -> dict[str, str]:
        return {k: repr(getattr(self, k)) for k in self.RENDER_FIELDS}

    @classmethod
    def preset(cls, name: str, factors: str = "all") -> "LookConfig":
        """``plain`` (the defaults) or ``real`` (the realism factors on; ``factors`` a comma list of
        ``FACTORS`` to switch on only some of them)."""
        from models.errors import BadInput
        if name == "plain":
            return cls()
        if name != "real":
            raise BadInput(f"look preset {name!r}: expected plain or real")
        on = set(cls.FACTORS) if factors == "all" else {f.strip() for f in factors.split(",") if f.strip()}
        bad = on - set(cls.FACTORS)
        if bad:
            raise BadInput(f"look factors {sorted(bad)}: known {', '.join(cls.FACTORS)}")
        c = cls()
        if "texture" in on:
            c.texture_p = 0.85
        if "light" in on:
            c.fill_light_p, c.side_light_p = 0.5, 0.25
        if "background" in on:
            c.extra_backgrounds, c.clutter_p, c.p_image_background = True, 0.35, 0.6
        if "occluders" in on:
            c.glasses_p, c.occluder_p = 0.2, 0.2
        if "hair" in on:
            c.hair_p, c.hat_p = 0.35, 0.12
        if "camera" in on:
            c.lowres_p, c.motion_blur_p, c.gray_p, c.blur_p = 0.3, 0.15, 0.15, 0.5
        if "crop_out" in on:
            c.crop_out_p = 0.1
        if "shadows" in on:
            c.shadow_p = 0.7
        if "lashes" in on:
            c.lash_p = 0.8
        return c


def _rgb8(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    elif a.dtype != np.uint8:
        a = (255 * a.astype(np.float32) / max(float(a.max()), 1e-6)).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    return np.ascontiguousarray(a[..., :3].astype(np.uint8))


@lru_cache(maxsize=2)
def background_bank(extra: bool = False) -> tuple[np.ndarray, ...]:
    """scikit-image's bundled pictures as RGB uint8 (loaded once); ``extra`` adds ``EXTRA_BACKGROUND_FILES``."""
    import importlib
    from pathlib import Path
    import skimage.data
    out = [_rgb8(getattr(skimage.data, name)()) for name in BACKGROUND_IMAGES]
    if extra:
        for pkg, rel in EXTRA_BACKGROUND_FILES:
            path = Path(importlib.import_module(pkg).__file__).parent / rel
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is not None:          # a package version without the file: one picture fewer
                out.append(np.ascontiguousarray(img[..., ::-1]))
    return tuple(out)


def clutter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random filled shapes, lines and text over a background (things behind a person)."""
    out = img.copy()
    s = img.shape[0]
    for _ in range(int(rng.integers(2, 9))):
        col = tuple(int(c) for c in rng.uniform(0, 255, 3))
        k = rng.integers(4)
        p = rng.uniform(0, s, 2).astype(int)
        if k == 0:
            q = p + rng.uniform(-s / 2, s / 2, 2).astype(int)
            cv2.rectangle(out, tuple(int(v) for v in p), tuple(int(v) for v in q), col, -1)
        elif k == 1:
            cv2.ellipse(out, tuple(int(v) for v in p), tuple(int(v) for v in rng.uniform(5, s / 4, 2)),
                        float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        elif k == 2:
            q = rng.uniform(0, s, 2).astype(int)
            cv2.line(out, tuple(int(v) for v in p), tuple(int(v) for v in q), col, int(rng.integers(1, 12)), cv2.LINE_AA)
        else:
            txt = "".join(rng.choice(list("ABCDEFGHKMNPRSTUVWXYZ0123456789 "), int(rng.integers(3, 10))))
            cv2.putText(out, txt, tuple(int(v) for v in p), int(rng.integers(0, 7)), float(rng.uniform(0.5, 2.5)),
                        col, int(rng.integers(1, 4)), cv2.LINE_AA)
    return out


@lru_cache(maxsize=1)
def _region_weights() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(neutral vertices, lip weight, brow weight) on the render vertices, from distances to the
    neutral MediaPipe lip / eyebrow landmarks."""
    from models.landmarks.renderer import head_mesh
    mesh = head_mesh()
    lm = face_model().basis[0].numpy()                       # neutral landmarks (478, 3)
    c = connections()
    def weight(names, sigma):
        edges = np.array([e for n in names for e in c[n]])
        s = np.linspace(0, 1, 8)[None, :, None]
        pts = (lm[edges[:, 0]][:, None] * (1 - s) + lm[edges[:, 1]][:, None] * s).reshape(-1, 3)
        d2 = ((mesh.neutral[:, None, :] - pts[None]) ** 2).sum(-1).min(1)
        return np.exp(-d2 / (2 * sigma ** 2)).astype(np.float32)
    return mesh.neutral, weight(["FACEMESH_LIPS"], 0.15), weight(["FACEMESH_LEFT_EYEBROW", "FACEMESH_RIGHT_EYEBROW"], 0.3)


def _hair_weight(neutral: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Scalp coverage in [0, 1]: above a random hairline (MediaPipe's forehead point 10 is at y = 9.6 cm)
    and behind the ears above their lower end."""
    sig = lambda v: 1 / (1 + np.exp(-v))  # noqa: E731
    y, z = neutral[:, 1], neutral[:, 2]
    front = sig((y - (9.6 + rng.uniform(-0.8, 1.5))) / 0.4)
    back = sig((rng.uniform(0.5, 2.5) - z) / 0.6) * sig((y - rng.uniform(-1.0, 2.0)) / 0.6)
    return np.maximum(front, back).astype(np.float32)


def skin_albedo(mesh: HeadMesh, rng: np.random.Generator) -> np.ndarray:
    """(V, 3) skin colour of one identity."""
    neutral, lips, brows = _region_weights()
    t = rng.uniform() ** 1.3                                 # more light than dark tones, all reached
    tone = SKIN_LIGHT * (1 - t) + SKIN_DARK * t
    grey = tone.mean()
    tone = (grey + (tone - grey) * rng.uniform(0.7, 1.3)) * rng.uniform(0.9, 1.1)   # saturation, brightness
    tone = tone * np.array([1.0, 1.0, rng.uniform(0.9, 1.1)])                       # slight yellow / pink
    field = np.zeros(len(neutral), np.float32)
    for _ in range(6):
        k = rng.normal(size=3) * rng.uniform(0.15, 0.7)
        field += np.cos(neutral @ k + rng.uniform(0, 2 * np.pi)).astype(np.float32)
    var = 1 + rng.uniform(0.02, 0.08) * field[:, None] / 2.5
    skin = tone[None] * var
    lip_col = tone * np.array([1.0, 0.62, 0.62]) * rng.uniform(0.75, 1.0)
    skin = skin * (1 - lips[:, None]) + lip_col[None] * lips[:, None]
    skin = skin * (1 - rng.uniform(0.1, 0.6) * brows[:, None])
    if rng.uniform() < HAIR_P:
        hair = _hair_weight(neutral, rng)[:, None]
        col = HAIR_PALETTE[rng.integers(len(HAIR_PALETTE))] * rng.uniform(0.8, 1.2)
        strands = 1 + 0.15 * np.cos(neutral @ (rng.normal(size=3) * 4.0))[:, None]
        skin = skin * (1 - hair) + np.clip(col[None] * strands, 0, 1) * hair
    skin[mesh.labels == GUMS] = tone * np.array([1.0, 0.55, 0.55])
    return np.clip(skin, 0, 1).astype(np.float32)


def sample_background(rng: np.random.Generator, size: int, cfg: LookConfig) -> np.ndarray:
    bg = _background(rng, size, cfg)
    if cfg.clutter_p > 0 and rng.uniform() < cfg.clutter_p:
        bg = clutter(bg, rng)
    return bg


def _background(rng: np.random.Generator, size: int, cfg: LookConfig) -> np.ndarray:
    u = rng.uniform()
    if u < cfg.p_image_background:
        bank = background_bank(cfg.extra_backgrounds)
        img = bank[rng.integers(len(bank))]
        h, w = img.shape[:2]
        side = int(rng.uniform(0.3, 1.0) * min(h, w))
        y, x = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
        crop = cv2.resize(img[y:y + side, x:x + side], (size, size), interpolation=cv2.INTER_AREA)
        if rng.uniform() < 0.5:
            crop = crop[:, ::-1]
        return np.ascontiguousarray(crop)
    u -= cfg.p_image_background
    if u < cfg.p_gradient:
        a, b = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
        ang = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:size, 0:size] / size - 0.5
        s = np.clip(xx * np.cos(ang) + yy * np.sin(ang) + 0.5, 0, 1)[..., None]
        return (a * (1 - s) + b * s).astype(np.uint8)
    u -= cfg.p_gradient
    if u < cfg.p_noise_background:
        cells = int(rng.integers(2, 32))
        small = rng.uniform(0, 255, (cells, cells, 3)).astype(np.float32)
        return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)
    return np.broadcast_to(rng.uniform(0, 255, 3).astype(np.uint8), (size, size, 3)).copy()


def sample_appearance(mesh: HeadMesh, rng: np.random.Generator, size: int = 256,
                      cfg: LookConfig | None = None) -> Appearance:
    cfg = cfg or LookConfig()
    iris = IRIS_PALETTE[rng.integers(len(IRIS_PALETTE))] * rng.uniform(0.8, 1.2, 3)
    spec = np.array([PART_SPECULAR[lab] for lab in range(7)], np.float32)[mesh.labels]
    spec[mesh.labels == SKIN] *= rng.uniform(0.2, 2.5)
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.8                                    # from the camera's side
    warm = rng.uniform(-0.15, 0.15)
    color = rng.uniform(0.6, 1.1) * np.array([1 + warm, 1.0, 1 - warm])
    ambient = rng.uniform(0.18, 0.55) * rng.uniform(0.9, 1.1, 3)
    exposure = rng.uniform(0.85, 1.35) / (ambient.mean() + 0.7 * color.mean())   # keep faces mostly well exposed
    color, ambient = color * exposure, ambient * exposure
    look = Appearance(base_albedo(mesh, skin_albedo(mesh, rng), np.clip(iris, 0, 1)), spec,
                      light_dir=d / np.linalg.norm(d), light_color=color, ambient=ambient,
                      shininess=float(rng.uniform(8, 48)), background=sample_background(rng, size, cfg))
    if cfg.side_light_p > 0 and rng.uniform() < cfg.side_light_p:     # hard side light: key from the side
        side = np.array([rng.choice([-1.0, 1.0]), rng.uniform(-0.4, 0.6), rng.uniform(0.0, 0.35)])
        look.light_dir = side / np.linalg.norm(side)
        look.ambient = look.ambient * rng.uniform(0.15, 0.45)
        look.light_color = look.light_color * rng.uniform(1.1, 1.6)
    if cfg.fill_light_p > 0 and rng.uniform() < cfg.fill_light_p:     # a coloured second light
        f = rng.normal(size=3)
        f[2] = abs(f[2]) + 0.3
        look.fill_dir = f / np.linalg.norm(f)
        look.fill_color = rng.uniform(0.1, 0.45) * exposure * 3 * rng.dirichlet([5.0, 5.0, 5.0])   # mean 1 per channel x level
    if cfg.texture_p > 0 and rng.uniform() < cfg.texture_p:
        from models.landmarks.texture import sample_texture
        hair = HAIR_PALETTE[rng.integers(len(HAIR_PALETTE))] * rng.uniform(0.8, 1.2)
        look.texture = sample_texture(rng, hair)
    if cfg.shadow_p > 0 and rng.uniform() < cfg.shadow_p:     # drawn last: the other draws stay as they were
        if rng.uniform() < 0.4:                                # a top light (ceiling, sun): brows and nose cast
            top = np.array([rng.uniform(-0.5, 0.5), rng.uniform(0.8, 1.6), rng.uniform(0.3, 1.0)])
            look.light_dir = top / np.linalg.norm(top)
        look.shadow = float(rng.uniform(0.6, 1.0))
        look.shadow_soft = float(np.exp(rng.uniform(0.0, np.log(8.0))))   # hard edge .. wide penumbra
        look.occlusion = float(rng.uniform(0.4, 1.0))
    if cfg.lash_p > 0 and rng.uniform() < cfg.lash_p:
        look.lashes = HAIR_PALETTE[rng.integers(len(HAIR_PALETTE))] * rng.uniform(0.15, 0.5)   # darker than hair
        look.lash_alpha = float(rng.uniform(0.35, 0.95))
    return look


def degrade(img: np.ndarray, rng: np.random.Generator, cfg: LookConfig | None = None,
            iod: float | None = None) -> np.ndarray:
    """Camera artefacts on an (H, W, 3) uint8 image; ``iod`` (the face's inter-ocular distance in px) lets
    ``lowres_p`` bring the face down to ``lowres_iod`` and back up."""
    cfg = cfg or LookConfig()
    x = img.astype(np.float32)
    if cfg.lowres_p > 0 and iod and rng.uniform() < cfg.lowres_p:
        h, w = x.shape[:2]
        f = min(1.0, rng.uniform(*cfg.lowres_iod) / iod)
        small = cv2.resize(x, (max(8, int(w * f)), max(8, int(h * f))), interpolation=cv2.INTER_AREA)
        x = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    if cfg.motion_blur_p > 0 and rng.uniform() < cfg.motion_blur_p:
        n = int(rng.integers(3, 12))
        k = np.zeros((n, n), np.float32)
        k[n // 2] = 1.0 / n
        rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        k = cv2.warpAffine(k, rot, (n, n))
        x = cv2.filter2D(x, -1, k / max(float(k.sum()), 1e-6))
    if rng.uniform() < cfg.blur_p:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, cfg.blur_sigma))
    if rng.uniform() < cfg.color_p:
        gain, bias, gamma = rng.uniform(0.7, 1.3), rng.uniform(-25, 25), rng.uniform(0.75, 1.35)
        x = 255 * (np.clip(x * gain + bias, 0, 255) / 255) ** gamma
    if rng.uniform() < cfg.noise_p:
        x = x + rng.normal(0, rng.uniform(1, cfg.noise_sigma), x.shape).astype(np.float32)
    if rng.uniform() < cfg.gray_p:
        x = np.repeat(x.mean(-1, keepdims=True), 3, -1)
    out = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    if rng.uniform() < cfg.jpeg_p:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
        out = cv2.imdecode(enc, cv2.IMREAD_UNCHANGED)
    return out


def jitter_matrix(rng: np.random.Generator, size: int, cfg: LookConfig | None = None) -> np.ndarray:
    """(2, 3) similarity warp: scale s about the crop centre, then a shift."""
    cfg = cfg or LookConfig()
    s = rng.uniform(*cfg.jitter_scale)
    dx, dy = rng.uniform(-cfg.jitter_shift_px, cfg.jitter_shift_px, 2)
    if cfg.crop_out_p > 0 and rng.uniform() < cfg.crop_out_p:   # part of the face leaves the crop
        a = rng.uniform(0, 2 * np.pi)
        dx, dy = rng.uniform(0.2, 0.35) * size * np.array([np.cos(a), np.sin(a)])
    c = size / 2
    return np.array([[s, 0, c - s * c + dx], [0, s, c - s * c + dy]], np.float64)


def render_samples(renderer, batch, rng: np.random.Generator, cfg: LookConfig | None = None,
                   augment: bool = True, alpha: bool = False):
    """Render a data-engine ``Batch`` (``full=True``) with random looks.

    Returns (N, H, W, 3) uint8 images and (N, 478, 3) float32 landmarks in the
    images' pixels. ``augment`` adds the artefacts and the crop jitter. ``alpha``
    (no augmentation) also returns the (N, H, W) uint8 coverage of the head."""
    from models.landmarks.renderer import composite
    cfg = cfg or LookConfig()
    size = renderer.camera.size
    imgs, lms, alphas = [], [], []
    for i in range(len(batch)):
        look = sample_appearance(renderer.mesh, rng, size, cfg)
        rgba = renderer.render_rgba(batch.identity[i], batch.coeffs[i], batch.rotation[i], batch.translation[i], look)
        img = composite(rgba, look.background)
        alphas.append(rgba[..., 3])
        lm = batch.landmarks478[i].numpy().astype(np.float32)
        if augment:
            img, lm = warp(img, lm, jitter_matrix(rng, size, cfg))
            img = degrade(img, rng, cfg)
        imgs.append(img)
        lms.append(lm)
    if not imgs:
        out = np.zeros((0, size, size, 3), np.uint8), np.zeros((0, 478, 3), np.float32), np.zeros((0, size, size), np.uint8)
    else:
        out = np.stack(imgs), np.stack(lms), np.stack(alphas)
    return out if alpha else out[:2]
