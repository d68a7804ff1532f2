"""Hair and hats drawn over a rendered face, placed from its 478 landmarks (2D, after rendering).

The renders' head is bald but for hair colour painted on the scalp; real photos have hair that stands
out of the skull's outline, falls over the forehead and down the sides of the face, and hats whose
band sits on the forehead. Both are drawn here in the face's own frame (``up`` from the chin to the
forehead, ``right`` across it, so they roll and scale with the head):

- hair: a volume around the upper face oval (scaled out 1.05-1.35x), short, or long locks past the chin
  (behind the face: the landmarks' hull stays visible); a fringe whose wavy, slanted edge comes down to
  between the top of the forehead and the brows; with long hair, curtains over the cheeks' outer band
  (never the nose). Strands are anisotropic noise along ``up``. Flat 2D layers: no shadows, no depth.
- hats: a dome over the top of the head down to a band on the forehead, and for caps a brim.

The landmarks stay the labels of the face under the hair, as MediaPipe's are.
"""
from __future__ import annotations

import cv2
import numpy as np

# MediaPipe's face oval, clockwise from the top of the forehead (FACEMESH_FACE_OVAL as a path)
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377,
             152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
BROWS = (70, 63, 105, 66, 107, 336, 296, 334, 293, 300)
HAIR_COLOURS = np.array([[20, 15, 10], [45, 30, 18], [85, 55, 30], [160, 125, 80], [130, 130, 130],
                         [120, 55, 25], [230, 210, 170]], np.float32)


def _frame(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(centre, up, right, face height, face width) of landmarks ``p`` (478, 2) in pixels."""
    up = p[10] - p[152]
    h = float(np.linalg.norm(up))
    up = up / max(h, 1e-6)
    right = np.array([-up[1], up[0]])
    w = float(abs((p[454] - p[234]) @ right))
    return (p[10] + p[152]) / 2, up, right, max(h, 1.0), max(w, 1.0)


def _brow(p: np.ndarray, c: np.ndarray, up: np.ndarray, h: float) -> float:
    """The brows' height in face heights (~+0.2)."""
    return float(((p[list(BROWS)] - c) @ up).mean() / h)


def _coords(shape: tuple[int, int], c: np.ndarray, up: np.ndarray, right: np.ndarray, h: float, w: float):
    """Per-pixel face-frame coordinates: u along ``up`` in face heights (0 = centre, +0.5 = landmark 10),
    v along ``right`` in face widths."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    dx, dy = xx - c[0], yy - c[1]
    return (dx * up[0] + dy * up[1]) / h, (dx * right[0] + dy * right[1]) / w


def _fill(shape: tuple[int, int], pts: np.ndarray) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 255, cv2.LINE_AA)
    return m.astype(np.float32) / 255


def _hair_strands(shape: tuple[int, int], up: np.ndarray, length: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) noise in ~[0, 1] smeared along ``up`` (hair strands), mean ~0.5."""
    n = rng.normal(0, 1, shape).astype(np.float32)
    k = int(max(3, min(61, length))) | 1
    ker = np.zeros((k, k), np.float32)
    for t in np.linspace(-1, 1, 2 * k):
        ker[int(round((k - 1) / 2 * (1 - t * up[1]))), int(round((k - 1) / 2 * (1 + t * up[0])))] = 1
    s = cv2.filter2D(n, -1, ker / ker.sum())
    return np.clip(0.5 + s / (3 * max(float(s.std()), 1e-6)), 0, 1)


def blend(img: np.ndarray, layer: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """uint8 ``img`` with ``layer`` (any dtype, broadcast to it) over it at per-pixel opacity ``alpha`` (H, W) in [0, 1]."""
    a = alpha[..., None]
    return (img.astype(np.float32) * (1 - a) + layer.astype(np.float32) * a).clip(0, 255).astype(np.uint8)


def draw_hair(img: np.ndarray, lm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 with hair around and over the face of landmarks ``lm`` (478, 2+) in the image's pixels."""
    p = np.asarray(lm, np.float32)[:, :2]
    shape = img.shape[:2]
    c, up, right, h, w = _frame(p)
    u, v = _coords(shape, c, up, right, h, w)
    oval = p[list(FACE_OVAL)]
    rel = oval - c
    top = (rel @ up) / h                                     # -0.5 at the chin, +0.5 at the forehead
    grow = rng.uniform(1.05, 1.35)
    scale = np.where(top > -0.1, grow, 1.0 + (grow - 1.0) * np.clip((top + 0.5) / 0.4, 0, 1))
    outline = c + rel * scale[:, None] + up * h * rng.uniform(0.0, 0.12) * np.clip(top, 0, None)[:, None]
    volume = _fill(shape, outline)
    long_hair = rng.uniform() < 0.45
    if long_hair:                                            # two locks beside the face and the neck, past the chin
        at = lambda vu: c + right * w * vu[:, :1] + up * h * vu[:, 1:]   # noqa: E731  (v, u) -> pixels
        drop, outer = rng.uniform(0.15, 0.8), grow * rng.uniform(0.5, 0.65)
        for sgn in (-1.0, 1.0):
            k = int(rng.integers(4, 9))
            tips = np.stack([np.linspace(0.3, outer, k), -0.5 - drop + rng.uniform(-0.12, 0.12, k)], 1)
            lock = np.concatenate([[[0.3, 0.25]], tips, [[outer * rng.uniform(1.0, 1.2), -0.2], [outer, 0.25]]])
            volume = np.maximum(volume, _fill(shape, at(lock * np.array([sgn, 1.0]))))
    hull = _fill(shape, cv2.convexHull(p.astype(np.float32))[:, 0])   # the face as seen (a profile's nose too)
    brow = _brow(p, c, up, h)
    edge = rng.uniform(brow + 0.02, 0.55)                    # the fringe's mean edge, between brows and the top
    n = int(rng.integers(6, 20))
    wave = np.interp(v, np.linspace(-0.8, 0.8, n), rng.uniform(-1, 1, n)) * rng.uniform(0.01, 0.06)
    sweep = rng.uniform(-0.15, 0.15) * v                     # a parting: the fringe slants to one side
    open_face = hull * (u < edge + wave + sweep)
    if long_hair and rng.uniform() < 0.6:                    # curtains over the cheeks' outer band, not the nose
        inside = (_fill(shape, oval) > 0.5).astype(np.uint8)
        band = cv2.distanceTransform(inside, cv2.DIST_L2, 3) < rng.uniform(0.06, 0.16) * w
        nose = np.hypot(*(np.mgrid[0:shape[0], 0:shape[1]][::-1] - p[1].reshape(2, 1, 1))) > 0.2 * h
        open_face = open_face * ~(band & (inside > 0) & nose & (u < brow))
    alpha = np.clip(np.maximum(volume, hull) - open_face, 0, 1)
    alpha = cv2.GaussianBlur(alpha, (0, 0), max(0.5, 0.004 * h))
    col = HAIR_COLOURS[rng.integers(len(HAIR_COLOURS))] * rng.uniform(0.7, 1.25)
    s = _hair_strands(shape, up, 0.25 * h, rng)
    shade = (0.7 + 0.6 * s) * (1 + 0.25 * np.clip(u - 0.3, 0, 1))     # a lighter crown
    layer = np.clip(col[None, None] * shade[..., None], 0, 255)
    return blend(img, layer, alpha * rng.uniform(0.85, 1.0))


def draw_hat(img: np.ndarray, lm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 with a hat (beanie or cap) on the head of landmarks ``lm``."""
    p = np.asarray(lm, np.float32)[:, :2]
    shape = img.shape[:2]
    c, up, right, h, w = _frame(p)
    u, v = _coords(shape, c, up, right, h, w)
    brow = _brow(p, c, up, h)
    band = rng.uniform(brow + 0.06, 0.5)                     # the band's height on the forehead
    half_w = rng.uniform(0.55, 0.72)
    crown = rng.uniform(0.35, 0.7)                           # the dome's height above the band
    dome = ((v / half_w) ** 2 + (np.clip(u - band, 0, None) / crown) ** 2 <= 1) & (u >= band)
    alpha = dome.astype(np.float32)
    col = rng.uniform(0, 255, 3).astype(np.float32) if rng.uniform() < 0.6 else np.full(3, rng.uniform(10, 90), np.float32)
    shade = 0.75 + 0.35 * np.clip((u - band) / crown, 0, 1) + 0.15 * np.clip(v, -1, 1) * rng.choice([-1.0, 1.0])
    if rng.uniform() < 0.5:                                  # a cap's brim: a flat ellipse at the band, darker
        bw, bh = half_w * rng.uniform(0.9, 1.2), rng.uniform(0.05, 0.14)
        off = rng.uniform(-0.3, 0.3)                         # the brim turns with the yaw of the head
        brim = (((v - off * 0.3) / bw) ** 2 + ((u - band) / bh) ** 2) <= 1
        alpha = np.maximum(alpha, brim.astype(np.float32))
        shade = np.where(brim & ~dome, 0.6, shade)
    else:                                                    # a beanie's knit: stripes along the band
        shade = shade * (1 + 0.08 * np.sin((v * w) / max(1.5, 0.02 * w) * np.pi))
    alpha = cv2.GaussianBlur(alpha, (0, 0), max(0.5, 0.003 * h))
    layer = np.clip(col[None, None] * shade[..., None], 0, 255)
    return blend(img, layer, alpha)


def cover_head(img: np.ndarray, lm: np.ndarray, rng: np.random.Generator, cfg) -> np.ndarray:
    """Hair with probability ``cfg.hair_p``, then a hat with ``cfg.hat_p`` (no draws when both are 0)."""
    if cfg.hair_p > 0 and rng.uniform() < cfg.hair_p:
        img = draw_hair(img, lm, rng)
    if cfg.hat_p > 0 and rng.uniform() < cfg.hat_p:
        img = draw_hat(img, lm, rng)
    return img
