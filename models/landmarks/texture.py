"""Procedural detail maps in ICT's UV space: brows, lip colour, stubble and beards, wrinkles, pores, blemishes, makeup.

ICT-FaceKit ships texture coordinates but no textures. The face sits in the unit square of UV space seen
frontally (forehead at v ~ 0.92, chin at v ~ 0.28); the rest of the head continues in u in [1, 2]. A map
is (H, 2H, 3) uint8 covering u in [0, 2] left to right and v from 1 (top row) to 0, value 128 = x1: the
renderer multiplies the skin's per-vertex albedo by 2 x map / 255 (``renderer.Appearance.texture``).
The features are drawn at the UV positions of MediaPipe's landmarks on the ICT head, so a brow is drawn
where the eyebrow landmarks are, a beard below the mouth, and so on; what each one is drawn with
is random per sample.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from models.face.face_model import face_model

MAP_H = 256
NEUTRAL = 128
# MediaPipe landmark index chains (the face mesh's own contours)
LIPS_OUTER = (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291, 409, 270, 269, 267, 0, 37, 39, 40, 185)
LIPS_INNER = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 415, 310, 311, 312, 13, 82, 81, 80, 191)
BROWS = ((70, 63, 105, 66, 107), (46, 53, 52, 65, 55), (300, 293, 334, 296, 336), (276, 283, 282, 295, 285))
UPPER_LIDS = ((33, 246, 161, 160, 159, 158, 157, 173, 133), (263, 466, 388, 387, 386, 385, 384, 398, 362))
# lower face (jaw line ear to ear) closed over the cheeks and under the nose: where a beard grows
BEARD = (234, 93, 132, 58, 172, 136, 150, 149, 176, 148, 152, 377, 400, 378, 379, 365, 397, 288, 361, 323, 454,
         376, 411, 425, 426, 322, 2, 92, 206, 205, 187, 147)
FOREHEAD = ((105, 66, 107, 9, 336, 296, 334), )
NASOLABIAL = ((129, 203, 206, 216, 212), (358, 423, 426, 436, 432))


@lru_cache(maxsize=1)
def landmark_uv() -> np.ndarray:
    """(478, 2) UV of each MediaPipe landmark on the ICT head (barycentric over its triangle's vertices)."""
    from models.landmarks.renderer import vertex_uv
    fm = face_model()
    uv = vertex_uv()
    v = np.asarray(fm.lm_vertices)
    b = np.asarray(fm.lm_bary, np.float32)
    return (uv[v] * b[..., None]).sum(1)


def _px(idx, h: int = MAP_H) -> np.ndarray:
    uv = landmark_uv()[list(idx)]
    return np.stack([uv[:, 0] * h, (1 - uv[:, 1]) * h], 1)


def _poly(idx, h: int) -> np.ndarray:
    return np.round(_px(idx, h) * 4).astype(np.int32)   # 2 bits of sub-pixel precision (cv2 shift=2)


def _mask(draw, h: int, blur: float) -> np.ndarray:
    m = np.zeros((h, 2 * h), np.uint8)
    draw(m)
    m = m.astype(np.float32) / 255
    return cv2.GaussianBlur(m, (0, 0), blur) if blur > 0 else m


def _tint(x: np.ndarray, mask: np.ndarray, factor) -> np.ndarray:
    """Blend the map toward ``x * factor`` (per-channel multiplier) under ``mask``."""
    f = np.asarray(factor, np.float32)
    return x * (1 - mask[..., None]) + x * f * mask[..., None]


def _dots(h: int, rng: np.random.Generator, n: int, region: np.ndarray, radius: tuple[float, float]) -> np.ndarray:
    """A mask of about ``n`` random dots inside ``region`` (float mask > 0.5), radii ``radius`` px."""
    ys, xs = np.nonzero(region > 0.5)
    m = np.zeros(region.shape, np.float32)
    if len(ys) == 0:
        return m
    pick = rng.integers(0, len(ys), n)
    m[ys[pick], xs[pick]] = 1.0
    r = float(rng.uniform(*radius))
    if r > 0.6:
        m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(r) + 1, 2 * int(r) + 1)))
    return cv2.GaussianBlur(m, (0, 0), 0.5)


def _strands(h: int, rng: np.random.Generator, n: int, region: np.ndarray, length: float, angle: float,
             spread: float) -> np.ndarray:
    """Short hair strokes inside ``region``, direction ``angle`` +- ``spread`` (radians, image axes)."""
    ys, xs = np.nonzero(region > 0.5)
    m = np.zeros(region.shape, np.uint8)
    if len(ys) == 0 or n <= 0:
        return m.astype(np.float32)
    pick = rng.integers(0, len(ys), n)
    a = angle + rng.uniform(-spread, spread, n)
    d = (length * rng.uniform(0.5, 1.2, n) / 2)[:, None] * np.stack([np.cos(a), np.sin(a)], 1)
    c = np.stack([xs[pick], ys[pick]], 1).astype(np.float64)
    segs = np.round(np.stack([c - d, c + d], 1) * 4).astype(np.int32)        # (n, 2, 2), 2 sub-pixel bits
    cv2.polylines(m, list(segs), False, 255, 1, cv2.LINE_AA, 2)
    return m.astype(np.float32) / 255


def sample_texture(rng: np.random.Generator, hair_color: np.ndarray, h: int = MAP_H) -> np.ndarray:
    """One random detail map (h, 2h, 3) uint8; ``hair_color`` (3,) in [0, 1] colours brows, stubble and beard
    relative to a mid skin tone."""
    x = np.ones((h, 2 * h, 3), np.float32)
    # pores / fine skin grain and a low-frequency blotchiness
    grain = cv2.GaussianBlur(rng.standard_normal((h, 2 * h), np.float32), (0, 0), 0.7)
    blotch = cv2.resize(rng.normal(0, 1, (12, 24)).astype(np.float32), (2 * h, h), interpolation=cv2.INTER_CUBIC)
    x *= (1 + rng.uniform(0.03, 0.1) * grain + rng.uniform(0.0, 0.05) * blotch)[..., None]
    face = _mask(lambda m: cv2.fillPoly(m, [_poly(BEARD[:21] + (284, 10, 54), h)], 255, cv2.LINE_AA, 2), h, 0)
    dark = np.clip(np.asarray(hair_color, np.float32) / 0.6, 0.05, 1.0)   # hair relative to skin (~0.6 grey)
    # blemishes, freckles, moles
    if rng.uniform() < 0.6:
        spots = _dots(h, rng, int(rng.integers(3, 80)), face, (0.3, 1.2))
        x = _tint(x, spots * rng.uniform(0.2, 0.7), rng.choice([[0.75, 0.6, 0.5], [0.95, 0.7, 0.7]]))
    # wrinkles: forehead lines and nasolabial folds
    if rng.uniform() < 0.5:
        def lines(m):
            brow = _px(FOREHEAD[0], h)
            for k in range(int(rng.integers(1, 5))):
                off = (k + 1) * rng.uniform(8, 14) * h / 512
                pts = brow - [0, off]
                cv2.polylines(m, [np.round(pts * 4).astype(np.int32)], False, 255, 1, cv2.LINE_AA, 2)
            for chain in NASOLABIAL:
                cv2.polylines(m, [_poly(chain, h)], False, 255, 1, cv2.LINE_AA, 2)
        x = _tint(x, _mask(lines, h, 1.0) * rng.uniform(0.3, 0.8), 0.75)
    # brows: a darker band plus strands along it
    brow_band = _mask(lambda m: [cv2.polylines(m, [_poly(c, h)], False, 255, max(2, int(rng.integers(6, 14) * h / 512)),
                                               cv2.LINE_AA, 2) for c in BROWS], h, 1.5)
    strength = rng.uniform(0.3, 1.0)
    x = _tint(x, brow_band * strength * 0.7, dark)
    x = _tint(x, _strands(h, rng, int(300 * strength), brow_band, 7 * h / 512, 0.0, 0.6) * strength, dark)
    # lips: colour (natural or lipstick) with a darker outline
    lips = _mask(lambda m: (cv2.fillPoly(m, [_poly(LIPS_OUTER, h)], 255, cv2.LINE_AA, 2),
                            cv2.fillPoly(m, [_poly(LIPS_INNER, h)], 0, cv2.LINE_AA, 2)), h, 1.2)
    lip_tint = rng.choice([[0.95, 0.7, 0.72], [0.85, 0.55, 0.6], [1.0, 0.45, 0.5], [0.7, 0.35, 0.45], [0.9, 0.62, 0.55]])
    x = _tint(x, lips * rng.uniform(0.3, 1.0), lip_tint)
    # stubble or beard (grows on some faces only)
    u = rng.uniform()
    if u < 0.35:
        beard = _mask(lambda m: cv2.fillPoly(m, [_poly(BEARD, h)], 255, cv2.LINE_AA, 2), h, 4.0)
        beard = beard * (1 - np.clip(lips * 1.5, 0, 1))
        if u < 0.2:    # stubble: dense dots
            dots = _dots(h, rng, int(rng.integers(800, 2500)), beard, (0.0, 0.5))
            x = _tint(x, np.clip(dots * beard * 1.5, 0, 1) * rng.uniform(0.3, 0.8), dark)
            x = _tint(x, beard * rng.uniform(0.05, 0.25), dark)
        else:          # beard: filled, with strands
            x = _tint(x, beard * rng.uniform(0.5, 0.95), dark)
            x = _tint(x, _strands(h, rng, 1200, beard, 8 * h / 512, np.pi / 2, 0.5) * 0.5, dark * 0.6)
    # makeup: eye shadow above the upper lids
    if rng.uniform() < 0.15:
        shadow = _mask(lambda m: [cv2.polylines(m, [_poly(c, h)], False, 255, max(2, int(12 * h / 512)), cv2.LINE_AA, 2)
                                  for c in UPPER_LIDS], h, 3.0)
        x = _tint(x, shadow * rng.uniform(0.3, 0.8), rng.uniform(0.4, 1.0, 3))
    return np.clip(x * NEUTRAL + 0.5, 0, 255).astype(np.uint8)
