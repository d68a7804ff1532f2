"""Measured properties of the foundation, shared by the tests and the report scripts."""
from __future__ import annotations

import numpy as np
import torch

from models.face.face_model import face_model
from models.face.geometry import umeyama
from models.face.topology import canonical_mesh, regions146, subset146


def alignment_to_canonical() -> dict[str, float]:
    """MNE (%, 3D distances / IOD) of ICT's neutral 146 landmarks vs MediaPipe's canonical mesh
    after a similarity alignment on all 146: the identity/topology gap of the registration."""
    fm = face_model()
    sub = subset146()
    ours = fm.landmarks(torch.zeros(1, 100), torch.zeros(1, 52), sub)[0].double().numpy()
    mp = canonical_mesh()[0][sub].astype(np.float64)
    s, r, t = umeyama(ours, mp)
    aligned = (s * (r @ ours.T)).T + t
    reg = regions146()
    iod = np.linalg.norm(mp[reg.left_outer] - mp[reg.right_outer])
    err = np.linalg.norm(aligned - mp, axis=1) / iod * 100
    return {"lips": float(err[reg.lips].mean()), "eyes": float(err[reg.eyes].mean()),
            "avg": float(err.mean()), "max": float(err.max())}
