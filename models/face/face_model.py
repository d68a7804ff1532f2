"""The ICT-FaceKit morphable head driven by MediaPipe's 52 blendshape coefficients.

``mesh = neutral + identity_modes^T id + expression_modes^T A c`` where ``c`` is
in MediaPipe's order and ``A`` maps it to ICT's 53 shapes (browInnerUp and
cheekPuff drive both ICT halves; ``_neutral`` drives nothing). ICT's eyeLook*
shapes move only the eyelids, so the eyeballs (and the iris landmarks) are
rotated here about each eyeball's centre:

    horizontal angle = 30 deg x (eyeLookOut - eyeLookIn)   (toward the temple is "out")
    vertical angle   = 25 deg x (eyeLookUp  - eyeLookDown)

Head coordinates are ICT's: cm, +x subject's left, +y up, +z out of the face.
The 478 MediaPipe landmarks are barycentric combinations of ICT vertices
(``models/face/data/mediapipe_on_ict.npz``), so they are linear in identity and
expression weights; only the iris points need the rotation.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from models.face import ict

from models.face import registration
from models.face.topology import LEFT_IRIS, RIGHT_IRIS, blendshape_names

GAZE_H_DEG = 30.0
GAZE_V_DEG = 25.0
N_ID = 100
N_ICT = 53


def mediapipe_to_ict() -> np.ndarray:
    """(52, 53) matrix: ICT weights = c52 @ A."""
    names = blendshape_names()
    ict_names = list(ict.load_ict()["expression_names"])
    a = np.zeros((52, N_ICT), np.float32)
    for i, n in enumerate(names):
        if n == "_neutral":
            continue
        base = n[:-4] if n.endswith("Left") else n[:-5] if n.endswith("Right") else n
        if n in ict_names:           # jawLeft, mouthRight, ... are single shapes in ICT too
            a[i, ict_names.index(n)] = 1
        elif base != n:
            a[i, ict_names.index(base + ("_L" if n.endswith("Left") else "_R"))] = 1
        else:  # browInnerUp, cheekPuff: ICT splits them
            a[i, ict_names.index(n + "_L")] = 1
            a[i, ict_names.index(n + "_R")] = 1
    return a


def _fit_sphere_centre(p: np.ndarray) -> np.ndarray:
    a = np.c_[2 * p, np.ones(len(p))]
    return np.linalg.lstsq(a, (p ** 2).sum(1), rcond=None)[0][:3]


class FaceModel:
    """Landmarks (and meshes) of the ICT head, batched in torch."""

    def __init__(self):
        d = ict.load_ict()
        self.names = blendshape_names()
        self.A = torch.from_numpy(mediapipe_to_ict())
        verts, bary = registration.load()
        self.lm_vertices, self.lm_bary = verts, bary
        # landmark basis rows: [neutral; 100 identity modes; 53 expression modes], each (478, 3)
        def gather(x):  # (..., V, 3) -> (..., 478, 3)
            return (x[..., verts, :] * bary[:, :, None]).sum(-2)
        basis = np.concatenate([gather(d["neutral"])[None], gather(d["identity_modes"]),
                                gather(d["expression_modes"])])
        self.basis = torch.from_numpy(basis.astype(np.float32))          # (154, 478, 3)
        # eyeball pivots: sclera mean (linear in identity) + the neutral offset to the sphere centre
        piv = []
        for scl in (ict.LEFT_SCLERA, ict.RIGHT_SCLERA):
            sl = slice(scl.start, scl.stop)
            offset = _fit_sphere_centre(d["neutral"][sl].astype(np.float64)) - d["neutral"][sl].mean(0)
            rows = np.concatenate([(d["neutral"][sl].mean(0) + offset)[None], d["identity_modes"][:, sl].mean(1),
                                   np.zeros((N_ICT, 3))])
            piv.append(rows)
        self.pivot_basis = torch.from_numpy(np.stack(piv, 1).astype(np.float32))   # (154, 2, 3) [left, right]
        self._idx = {n: i for i, n in enumerate(self.names)}
        self._sub_cache: dict[tuple, tuple] = {}

    # ---- weights -------------------------------------------------------------------------
    def weights(self, identity: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
        """(B, 154) = [1, identity (100), ICT expression weights (53)]."""
        one = torch.ones(identity.shape[0], 1, dtype=identity.dtype, device=identity.device)
        return torch.cat([one, identity, coeffs @ self.A], 1)

    def gaze_rotations(self, coeffs: torch.Tensor) -> torch.Tensor:
        """(B, 2, 3, 3) eyeball rotations [left, right] from the eyeLook coefficients."""
        i = self._idx
        out = []
        for side, out_sign in (("Left", 1.0), ("Right", -1.0)):
            h = torch.deg2rad(torch.tensor(GAZE_H_DEG)) * out_sign * (
                coeffs[:, i["eyeLookOut" + side]] - coeffs[:, i["eyeLookIn" + side]])
            v = torch.deg2rad(torch.tensor(GAZE_V_DEG)) * (
                coeffs[:, i["eyeLookUp" + side]] - coeffs[:, i["eyeLookDown" + side]])
            ch, sh, cv, sv = torch.cos(h), torch.sin(h), torch.cos(v), torch.sin(v)
            z, o = torch.zeros_like(h), torch.ones_like(h)
            ry = torch.stack([torch.stack([ch, z, sh], -1), torch.stack([z, o, z], -1),
                              torch.stack([-sh, z, ch], -1)], -2)
            # rotate +z toward +y by v: Rx(-v)
            rx = torch.stack([torch.stack([o, z, z], -1), torch.stack([z, cv, sv], -1),
                              torch.stack([z, -sv, cv], -1)], -2)
            out.append(ry @ rx)
        return torch.stack(out, 1)

    # ---- landmarks -----------------------------------------------------------------------
    def _subset(self, points: tuple[int, ...]):
        if points not in self._sub_cache:
            p = torch.as_tensor(points)
            b = self.basis[:, p].reshape(self.basis.shape[0], -1)
            iris_l = [k for k, q in enumerate(points) if q in LEFT_IRIS]
            iris_r = [k for k, q in enumerate(points) if q in RIGHT_IRIS]
            self._sub_cache[points] = (b, torch.tensor(iris_l, dtype=torch.long), torch.tensor(iris_r, dtype=torch.long))
        return self._sub_cache[points]

    def identity_part(self, identity: torch.Tensor, points=None):
        """What depends only on identity: (neutral + identity) landmarks (B, K, 3) and eyeball pivots (B, 2, 3).
        Reused across the iterations of a fit, where the identity is fixed."""
        points = tuple(range(478)) if points is None else tuple(int(q) for q in points)
        b, _, _ = self._subset(points)
        one = torch.ones(identity.shape[0], 1, dtype=identity.dtype)
        w = torch.cat([one, identity], 1)
        x = (w @ b[:1 + N_ID]).reshape(len(w), len(points), 3)
        piv = torch.einsum("bk,kec->bec", w, self.pivot_basis[:1 + N_ID])
        return x, piv

    def landmarks(self, identity: torch.Tensor, coeffs: torch.Tensor, points=None, id_part=None) -> torch.Tensor:
        """(B, K, 3) landmarks in head coordinates; ``points`` indexes the 478 (default all).
        ``id_part`` (from :meth:`identity_part` with the same points) skips the identity product."""
        points = tuple(range(478)) if points is None else tuple(int(q) for q in points)
        b, il, ir = self._subset(points)
        x_id, piv = id_part if id_part is not None else self.identity_part(identity, points)
        x = x_id + ((coeffs @ self.A) @ b[1 + N_ID:]).reshape(len(coeffs), len(points), 3)
        if len(il) or len(ir):
            rot = self.gaze_rotations(coeffs)
            x = x.clone()
            for e, idx in ((0, il), (1, ir)):
                if len(idx):
                    c = piv[:, e:e + 1]
                    x[:, idx] = (x[:, idx] - c) @ rot[:, e].transpose(1, 2) + c
        return x


@lru_cache(maxsize=1)
def face_model() -> FaceModel:
    return FaceModel()
