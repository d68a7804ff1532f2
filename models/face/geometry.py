"""Small geometry helpers used by the topology registration (numpy, not hot paths)."""
from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None):
    """Similarity (s, R, t) minimizing sum w |s R src + t - dst|^2."""
    w = np.ones(len(src)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    xs, xd = src - ms, dst - md
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    sgn = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sgn[2, 2] = -1
    r = u @ sgn @ vt
    var = (w * (xs ** 2).sum(1)).sum()
    s = np.trace(np.diag(d) @ sgn) / var
    return s, r, md - s * r @ ms


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, chunk: int = 32):
    """For each point, the closest point on any triangle (a, b, c): returns
    (triangle index (P,), barycentric (P, 3), distance (P,)). Ericson's region test, vectorized."""
    tri_i = np.zeros(len(p), np.int64)
    bary = np.zeros((len(p), 3))
    dist = np.zeros(len(p))
    ab, ac = b - a, c - a
    for s in range(0, len(p), chunk):
        q = p[s:s + chunk, None, :]
        ap, bp, cp = q - a, q - b, q - c
        d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
        d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
        d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
        va = d3 * d6 - d5 * d4
        vb = d5 * d2 - d1 * d6
        vc = d1 * d4 - d3 * d2
        denom = va + vb + vc
        with np.errstate(divide="ignore", invalid="ignore"):
            v_in = vb / denom
            w_in = vc / denom
            t_ab = d1 / (d1 - d3)
            t_ac = d2 / (d2 - d6)
            t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        u = np.stack([1 - v_in - w_in, v_in, w_in], -1)
        # edge and vertex regions override the interior solution
        regions = [
            ((d1 <= 0) & (d2 <= 0), (1, 0, 0)),
            ((d3 >= 0) & (d4 <= d3), (0, 1, 0)),
            ((d6 >= 0) & (d5 <= d6), (0, 0, 1)),
        ]
        e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        u = np.where(e_bc[..., None], np.stack([0 * t_bc, 1 - t_bc, t_bc], -1), u)
        u = np.where(e_ac[..., None], np.stack([1 - t_ac, 0 * t_ac, t_ac], -1), u)
        u = np.where(e_ab[..., None], np.stack([1 - t_ab, t_ab, 0 * t_ab], -1), u)
        for m, val in regions:
            u = np.where(m[..., None], np.asarray(val, float), u)
        u = np.nan_to_num(u, nan=1 / 3)
        x = u[..., 0:1] * a + u[..., 1:2] * b + u[..., 2:3] * c
        d = np.linalg.norm(x - q, axis=-1)
        k = d.argmin(1)
        r = np.arange(len(k))
        tri_i[s:s + chunk], bary[s:s + chunk], dist[s:s + chunk] = k, u[r, k], d[r, k]
    return tri_i, bary, dist


def closest_on_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray):
    """For each point, the closest point on any segment a-b: (segment index, t in [0,1], distance)."""
    ab = b - a
    t = ((p[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(t, 0, 1)
    x = a + t[..., None] * ab
    d = np.linalg.norm(x - p[:, None], axis=-1)
    k = d.argmin(1)
    r = np.arange(len(k))
    return k, t[r, k], d[r, k]
