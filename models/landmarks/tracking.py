"""The tracked crop: the similarity that levels the eyes and centres and scales the face.

MediaPipe's face mesh model never sees a raw detector box: its crop is rotated
so the eye line is horizontal and sized from the previous landmarks (of the
last frame in a video, or of a first pass on a still image). Ours does the
same. ``align_matrix(lm)`` maps crop pixels to the tracked crop: the 478
landmarks' centroid goes to the crop centre, their RMS distance from it to
``TRACK_RADIUS`` px, and the line from the right to the left outer eye corner
to the +x axis. Training shows the model tracked crops made from the true
landmarks with a perturbation (``TrackJitter``) about twice the size of the
error of a first pass (measured on held-out renders: centre 0.7-0.8 px, scale
1.6 %, roll 1.6-1.8 deg, one standard deviation).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER

TRACK_RADIUS = 44.0     # px in the 256 crop; the renders' true radii span 26-59 px (median 38)
SIZE = 256


@dataclass
class TrackJitter:
    shift_px: float = 1.5       # centre, per axis
    scale_sd: float = 0.03      # log scale
    roll_deg: float = 3.0


def align_matrix(lm: np.ndarray, radius: float = TRACK_RADIUS, size: int = SIZE, roll_deg: float = 0.0,
                 scale: float = 1.0, shift=(0.0, 0.0)) -> np.ndarray:
    """(2, 3) similarity from the frame of ``lm`` ((478, 2+) points) to the tracked crop; ``roll_deg``,
    ``scale`` and ``shift`` perturb it (the crop a slightly wrong first pass would give)."""
    p = np.asarray(lm, np.float64)[:, :2]
    if not np.isfinite(p).all():
        raise ValueError("landmarks to align on are not finite")
    c = p.mean(0)
    r = np.sqrt(((p - c) ** 2).sum(1).mean())
    if r < 1e-3:
        raise ValueError("landmarks to align on are all at one point")
    e = p[LEFT_EYE_OUTER] - p[RIGHT_EYE_OUTER]
    a = -np.arctan2(e[1], e[0]) + np.radians(roll_deg)
    k = radius / r * scale
    m = k * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t = np.array([size / 2, size / 2]) + np.asarray(shift, np.float64) - m @ c
    return np.hstack([m, t[:, None]])


def jittered_align_matrix(lm: np.ndarray, rng: np.random.Generator, jitter: TrackJitter | None = None,
                          size: int = SIZE) -> np.ndarray:
    j = jitter or TrackJitter()
    return align_matrix(lm, size=size, roll_deg=rng.normal(0, j.roll_deg), scale=float(np.exp(rng.normal(0, j.scale_sd))),
                        shift=rng.normal(0, j.shift_px, 2))


def invert(m: np.ndarray) -> np.ndarray:
    """The inverse of a (2, 3) affine map, in closed form (a 3x3 ``np.linalg.inv`` costs more than the video loop
    can spare per frame)."""
    (a, b, tx), (c, d, ty) = np.asarray(m, np.float64).tolist()
    det = a * d - b * c
    ia, ib, ic, id_ = d / det, -b / det, -c / det, a / det
    return np.array([[ia, ib, -(ia * tx + ib * ty)], [ic, id_, -(ic * tx + id_ * ty)]])


def map_points(lm: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(K, 3) points through a (2, 3) similarity: x, y mapped, z scaled by its scale."""
    out = np.asarray(lm, np.float32).copy()
    out[:, :2] = out[:, :2] @ m[:, :2].T.astype(np.float32) + m[:, 2].astype(np.float32)
    out[:, 2] *= float(np.sqrt(abs(np.linalg.det(m[:, :2]))))
    return out


def warp(img: np.ndarray, landmarks: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a (2, 3) similarity to an image (pixel-corner coordinates) and to (K, 3) landmarks."""
    import cv2
    h, w = img.shape[:2]
    # cv2 maps pixel centres: shift by half a pixel on both sides of the warp
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    mc = (np.linalg.inv(half) @ np.vstack([m, [0, 0, 1]]) @ half)[:2]
    out = cv2.warpAffine(img, mc, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
    return out, map_points(landmarks, m)


def two_pass(predict, images: np.ndarray, second_predict=None) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks of (N, 256, 256, 3) float crops the way the pipeline gets them from a still image:
    a first pass on the crop as given, then a second on the tracked crop the first pass's landmarks
    define (warped from the same crop), mapped back. ``predict``: (N, 256, 256, 3) -> (N, 478, 3);
    ``second_predict``: another predictor for the second pass (default ``predict``).
    Returns (second-pass landmarks, first-pass landmarks), both in the given crops' pixels."""
    first = predict(images)
    ms = [align_matrix(lm, size=images.shape[1]) for lm in first]
    tracked = np.stack([warp(im, lm, m)[0] for im, lm, m in zip(images, first, ms)])
    second = (second_predict or predict)(np.ascontiguousarray(tracked, np.float32))
    return np.stack([map_points(lm, invert(m)) for lm, m in zip(second, ms)]), first
