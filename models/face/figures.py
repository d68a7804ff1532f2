"""Figures of the foundation: prior histogram, the 478 landmarks on a projected ICT face."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from models.face import ict  # noqa: E402
from models.face.data_engine import DataEngine, euler_to_matrix  # noqa: E402
from models.face.topology import blendshape_names, regions478  # noqa: E402


def write_prior_histogram(coeffs: torch.Tensor, out: Path) -> Path:
    names = blendshape_names()
    c = coeffs.numpy()
    fig, axes = plt.subplots(6, 9, figsize=(20, 12), sharex=True)
    for k, ax in enumerate(axes.flat):
        if k >= 52:
            ax.axis("off")
            continue
        v = c[:, k]
        active = v[v > 0]
        ax.hist(active, bins=20, range=(0, 1), color="tab:blue")
        ax.set_title(f"{names[k]}\nactive {100 * len(active) / len(v):.1f}%", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"Blendshape prior: histogram of non-zero activations ({len(c):,} samples)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def draw_landmarks_on_ict(out: Path, coeffs: torch.Tensor | None = None, yaw_deg: float = 20.0) -> Path:
    """Project the posed ICT face (flat-shaded triangles) and draw its 478 landmarks on top."""
    eng = DataEngine()
    d = ict.load_ict()
    c = torch.zeros(1, 52) if coeffs is None else coeffs
    ident = torch.zeros(1, 100)
    w = eng.face.weights(ident, c)[0].numpy()
    mesh = d["neutral"] + np.tensordot(w[1:101], d["identity_modes"], 1) + np.tensordot(w[101:], d["expression_modes"], 1)
    lm = eng.face.landmarks(ident, c)
    z = torch.zeros(1)
    rot = euler_to_matrix(torch.tensor([float(np.radians(yaw_deg))]), z, z)
    cen = (lm @ rot.transpose(1, 2)).mean(1)
    t = torch.stack([-cen[:, 0], -cen[:, 1], -eng.cfg.camera.focal * 8.92 / 95 - cen[:, 2]], 1)
    px = eng.project(torch.from_numpy(mesh[None]).float(), rot, t)[0].numpy()
    lpx = eng.project(lm, rot, t)[0].numpy()
    tris = ict.triangles()
    cam_n = (rot[0].numpy() @ np.cross(mesh[tris[:, 1]] - mesh[tris[:, 0]], mesh[tris[:, 2]] - mesh[tris[:, 0]]).T).T
    facing = cam_n[:, 2] > 0
    shade = np.clip(cam_n[:, 2] / (np.linalg.norm(cam_n, axis=1) + 1e-9), 0, 1)
    order = np.argsort(px[tris, 2].mean(1))[::-1]    # far to near
    order = order[facing[order]]
    fig, ax = plt.subplots(figsize=(8, 8))
    from matplotlib.collections import PolyCollection
    polys = px[tris[order]][..., :2]
    col = np.c_[0.55 + 0.4 * shade[order, None].repeat(3, 1) * np.array([1.0, 0.85, 0.75]), np.ones(len(order))]
    ax.add_collection(PolyCollection(polys, facecolors=np.clip(col, 0, 1), edgecolors="none"))
    r = regions478()
    colors = np.full(478, "tab:blue", dtype=object)
    colors[r.lips] = "tab:red"
    colors[r.eyes] = "tab:green"
    ax.scatter(lpx[:, 0], lpx[:, 1], s=6, c=list(colors), zorder=3)
    s = eng.cfg.camera.size
    ax.set_xlim(0, s)
    ax.set_ylim(s, 0)
    ax.set_aspect("equal")
    ax.set_title(f"478 MediaPipe landmarks on the projected ICT head (yaw {yaw_deg:g} deg, 256x256 crop)\n"
                 "red: lips, green: eyes + irises, blue: rest")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
