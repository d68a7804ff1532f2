"""Glasses and occluders drawn over a rendered face, placed from its 478 landmarks (2D, after rendering).

Glasses: a frame around each eye (ellipse or rounded box sized from the eye's landmarks, so it turns and
foreshortens with the head), a bridge, temples toward the ears, a tinted lens with a bright reflection
streak. Occluders: a hand (a skin-coloured palm and fingers), a microphone (head and handle), or a plain
object (a coloured polygon), put over the mouth, a cheek, an eye or the chin. The landmarks stay the
labels of the face under them, as MediaPipe's are.
"""
from __future__ import annotations

import cv2
import numpy as np

from models.landmarks.hair import blend, cover_head

LEFT_EYE = (263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388, 466)
RIGHT_EYE = (33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161, 246)
TARGETS = (13, 14, 205, 425, 159, 386, 152, 1)     # mouth, cheeks, eyes, chin, nose tip
SKIN_TONES = np.array([[235, 200, 170], [200, 150, 120], [150, 100, 70], [90, 60, 40]], np.float32)


def draw_glasses(img: np.ndarray, lm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 with glasses on the face whose landmarks are ``lm`` (478, 2+) in the image's pixels."""
    p = np.asarray(lm, np.float32)[:, :2]
    iod = float(np.linalg.norm(p[263] - p[33]))
    frame_col = tuple(int(c) for c in (rng.uniform(0, 60, 3) if rng.uniform() < 0.7 else rng.uniform(60, 230, 3)))
    thick = max(1, int(round(iod * rng.uniform(0.015, 0.06))))
    lens = np.zeros(img.shape[:2], np.uint8)
    frame = np.zeros(img.shape[:2], np.uint8)
    box = rng.uniform() < 0.5
    grow = rng.uniform(1.25, 1.6)
    ends = []
    for eye in (LEFT_EYE, RIGHT_EYE):
        e = p[list(eye)]
        c = e.mean(0)
        axis = e[0] - e[8]                                     # outer to inner corner
        w = np.linalg.norm(axis) * grow / 2
        ang = float(np.degrees(np.arctan2(axis[1], axis[0])))
        h = max(w * rng.uniform(0.55, 0.85), 2.0)
        c = c + np.array([0.0, h * rng.uniform(-0.1, 0.15)])
        if box:
            rect = cv2.boxPoints(((float(c[0]), float(c[1])), (2 * w, 2 * h), ang)).astype(np.int32)
            cv2.fillPoly(lens, [rect], 255)
            cv2.polylines(frame, [rect], True, 255, thick, cv2.LINE_AA)
        else:
            ell = ((float(c[0]), float(c[1])), (2 * w, 2 * h), ang)
            cv2.ellipse(lens, ell, 255, -1)
            cv2.ellipse(frame, ell, 255, thick, cv2.LINE_AA)
        u = axis / max(np.linalg.norm(axis), 1e-6)
        ends.append((c + u * w, c - u * w))                    # (outer end, inner end)
    (lo, li), (ro, ri) = ends
    cv2.line(frame, tuple(int(v) for v in li), tuple(int(v) for v in ri), 255, thick, cv2.LINE_AA)
    for outer, ear in ((lo, p[454]), (ro, p[234])):
        cv2.line(frame, tuple(int(v) for v in outer), tuple(int(v) for v in ear), 255, thick, cv2.LINE_AA)
    out = img
    tint = rng.uniform(0, 255, 3) if rng.uniform() < 0.3 else np.full(3, rng.uniform(150, 255))
    out = blend(out, np.broadcast_to(tint, img.shape), lens.astype(np.float32) / 255 * rng.uniform(0.05, 0.5))
    # reflection: a bright slanted streak clipped to the lenses
    streak = np.zeros(img.shape[:2], np.uint8)
    c = p[list(LEFT_EYE) + list(RIGHT_EYE)].mean(0) + rng.uniform(-0.3, 0.3, 2) * iod
    d = np.array([np.cos(a := rng.uniform(0.6, 1.2)), -np.sin(a)]) * iod
    cv2.line(streak, tuple(int(v) for v in c - d), tuple(int(v) for v in c + d), 255,
             max(1, int(iod * rng.uniform(0.05, 0.2))), cv2.LINE_AA)
    streak = cv2.GaussianBlur(streak, (0, 0), max(0.5, iod * 0.02)).astype(np.float32) / 255 * (lens > 0)
    out = blend(out, np.full(img.shape, 255, np.uint8), streak * rng.uniform(0.2, 0.8))
    return blend(out, np.broadcast_to(np.array(frame_col, np.uint8), img.shape), frame.astype(np.float32) / 255)


def draw_occluder(img: np.ndarray, lm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 with a hand, microphone or object over part of the face of landmarks ``lm``."""
    p = np.asarray(lm, np.float32)[:, :2]
    iod = float(np.linalg.norm(p[263] - p[33]))
    t = p[TARGETS[rng.integers(len(TARGETS))]] + rng.normal(0, 0.15, 2) * iod
    mask = np.zeros(img.shape[:2], np.uint8)
    kind = rng.integers(3)
    ang = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(ang), np.sin(ang)])                   # toward where the occluder comes from
    if kind == 0:                                              # hand: palm + four fingers
        col = SKIN_TONES[rng.integers(len(SKIN_TONES))] * rng.uniform(0.85, 1.1)
        palm = t + d * iod * 0.9
        r = iod * rng.uniform(0.35, 0.55)
        cv2.ellipse(mask, (int(palm[0]), int(palm[1])), (int(r * 1.2), int(r)), float(np.degrees(ang)), 0, 360, 255, -1)
        perp = np.array([-d[1], d[0]])
        for k in range(4):
            base = palm + perp * (k - 1.5) * r * 0.5
            tip = base - d * r * rng.uniform(1.4, 2.2)
            cv2.line(mask, tuple(int(v) for v in base), tuple(int(v) for v in tip), 255,
                     max(2, int(r * 0.4)), cv2.LINE_AA)
        cv2.line(mask, tuple(int(v) for v in palm), tuple(int(v) for v in palm + d * iod * 3), 255, int(r * 1.6))
    elif kind == 1:                                            # microphone: head + handle
        col = rng.uniform(10, 90, 3) if rng.uniform() < 0.7 else rng.uniform(100, 220, 3)
        r = iod * rng.uniform(0.2, 0.35)
        cv2.circle(mask, (int(t[0]), int(t[1])), int(r), 255, -1, cv2.LINE_AA)
        end = t + d * iod * 3
        cv2.line(mask, (int(t[0]), int(t[1])), (int(end[0]), int(end[1])), 255, max(2, int(r * 0.7)), cv2.LINE_AA)
    else:                                                      # an object: a random polygon
        col = rng.uniform(0, 255, 3)
        n = int(rng.integers(3, 8))
        pts = t + rng.uniform(0.3, 0.9, (n, 1)) * iod * np.stack([np.cos(a := np.sort(rng.uniform(0, 2 * np.pi, n))),
                                                                   np.sin(a)], 1)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 255, cv2.LINE_AA)
    layer = np.broadcast_to(np.clip(col, 0, 255).astype(np.uint8), img.shape).astype(np.float32)
    shade = cv2.GaussianBlur(rng.normal(1, 0.08, img.shape[:2]).astype(np.float32), (0, 0), 3)[..., None]
    return blend(img, layer * shade, cv2.GaussianBlur(mask, (0, 0), 0.7).astype(np.float32) / 255)


def occlude(img: np.ndarray, lm: np.ndarray, rng: np.random.Generator, cfg) -> np.ndarray:
    """Hair and a hat (``models.landmarks.hair``, under the rest), glasses with probability ``cfg.glasses_p``,
    an occluder with ``cfg.occluder_p`` (no draws for a switch at 0)."""
    img = cover_head(img, lm, rng, cfg)
    if cfg.glasses_p > 0 and rng.uniform() < cfg.glasses_p:
        img = draw_glasses(img, lm, rng)
    if cfg.occluder_p > 0 and rng.uniform() < cfg.occluder_p:
        img = draw_occluder(img, lm, rng)
    return img
