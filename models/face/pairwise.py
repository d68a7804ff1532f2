"""The paper's 'pairwise blendshape difference' upper bound on the ICT neutral head.

Every blendshape fully activated alone (browInnerUp / cheekPuff drive both
ICT halves), the 146 landmarks of the frontal neutral identity projected by
the data engine's camera at the middle of its distance range; MNE between
every pair of these landmark sets, averaged over pairs per region.
"""
from __future__ import annotations

import itertools

import torch

from models.face.data_engine import DataEngine, euler_to_matrix, IOD_CM
from models.face.mne import per_sample


def frontal_pose(engine: DataEngine, n: int, p_head: torch.Tensor):
    cam, pc = engine.cfg.camera, engine.cfg.pose
    z = torch.zeros(n)
    rot = euler_to_matrix(z, z, z)
    dist = cam.focal * IOD_CM / (sum(pc.iod_px) / 2)
    c = p_head.mean(1)
    t = torch.stack([-c[:, 0], -c[:, 1], -dist - c[:, 2]], 1)
    return rot, t


def pairwise_difference(engine: DataEngine | None = None, exclude: tuple[str, ...] = ()) -> dict[str, float]:
    engine = engine or DataEngine()
    names = [n for n in engine.face.names if n != "_neutral" and n not in exclude]
    c = torch.zeros(len(names), 52)
    for k, n in enumerate(names):
        c[k, engine.face.names.index(n)] = 1.0
    ident = torch.zeros(len(names), 100)
    p = engine.face.landmarks(ident, c, engine.sub)
    rot, t = frontal_pose(engine, len(names), p[:1].expand(len(names), -1, -1))
    lm = engine.project(p, rot, t)[..., :2]
    i, j = zip(*itertools.combinations(range(len(names)), 2))
    e = per_sample(lm[list(i)], lm[list(j)])
    return {k: float(v.mean()) for k, v in e.items()}
