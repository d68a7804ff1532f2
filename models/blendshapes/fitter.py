"""Offline fitter: recover blendshape coefficients and a global rigid transform from landmarks.

Minimizes, for a batch of faces at once, the squared 2D (or 3D) landmark
error in units of the inter-ocular distance with L-BFGS over
    coefficients x (51; ``_neutral`` is derived), rotation (axis-angle),
    translation, log-scale, and optionally identity weights,
where ``p_cam = s R p_head(identity, x) + t`` is projected by the data
engine's camera. Slack terms ``rho * (relu(-x)^2 + relu(x - 1)^2)`` softly
hold x in [0, 1]; the result is clipped to [0, 1]. Identity fitting adds a
neutral-shape prior ``lambda_id * |id|^2`` (identity weights are N(0, 1)).
Stage 1 fits the rigid transform alone from a frontal start, stage 2 all.
The faces are independent, so the batch is one objective summed over faces.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from models.face.data_engine import IOD_CM, DataEngine
from models.errors import BadInput
from models.blendshapes.lbfgs import lbfgs_batched
from models.face.topology import regions146


@dataclass
class FitConfig:
    rigid_iters: int = 40
    iters: int = 200
    rho: float = 1e4             # slack penalty on coefficients outside [0, 1]
    ridge: float = 1e-3          # tiny pull toward 0 for shapes the landmarks cannot tell apart
    l1: float = 0.0              # sparsity prior l1 * sum(c): on noisy landmarks most shapes are near 0
    fit_identity: bool = False
    lambda_id: float = 1e-1


def axis_angle_to_matrix(w: torch.Tensor) -> torch.Tensor:
    theta = (w * w).sum(1, keepdim=True).clamp_min(1e-16).sqrt()
    k = w / theta
    kx, ky, kz = k.unbind(1)
    z = torch.zeros_like(kx)
    kmat = torch.stack([torch.stack([z, -kz, ky], 1), torch.stack([kz, z, -kx], 1),
                        torch.stack([-ky, kx, z], 1)], 1)
    s, c = theta.sin()[:, :, None], theta.cos()[:, :, None]
    eye = torch.eye(3).expand(len(w), 3, 3)
    return eye + s * kmat + (1 - c) * (kmat @ kmat)


def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    cos = ((r.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    theta = torch.acos(cos)
    v = torch.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], 1)
    return v / (2 * theta.sin()[:, None]).clamp_min(1e-8) * theta[:, None]


@dataclass
class FitResult:
    coeffs: torch.Tensor        # (N, 52), MediaPipe order, clipped to [0, 1]
    rotation: torch.Tensor      # (N, 3, 3)
    translation: torch.Tensor   # (N, 3)
    scale: torch.Tensor         # (N,)
    identity: torch.Tensor      # (N, 100) (the given one unless fitted)
    landmarks: torch.Tensor     # (N, 146, 2 or 3) of the fit, in the input's units
    seconds: float


class Fitter:
    def __init__(self, engine: DataEngine | None = None, cfg: FitConfig | None = None):
        self.engine = engine or DataEngine()
        self.cfg = cfg or FitConfig()

    def _model(self, x, w, t, log_s, ident, three_d: bool, id_part=None):
        eng = self.engine
        c = torch.cat([(1 - x.clamp(0, 1).max(1, keepdim=True).values), x], 1)
        p = eng.face.landmarks(ident, c, eng.sub, id_part=id_part)
        r = axis_angle_to_matrix(w)
        if three_d:
            return torch.exp(log_s)[:, None, None] * p @ r.transpose(1, 2) + t[:, None], c
        return eng.project(torch.exp(log_s)[:, None, None] * p, r, t)[..., :2], c

    def fit(self, landmarks: torch.Tensor, identity: torch.Tensor | None = None) -> FitResult:
        """landmarks: (N, 146, 2) pixels (engine camera) or (N, 146, 3) head-aligned cm."""
        y = torch.as_tensor(landmarks, dtype=torch.float32)
        if y.ndim != 3 or y.shape[1] != 146 or y.shape[2] not in (2, 3):
            raise BadInput(f"landmarks: expected (N, 146, 2) or (N, 146, 3), got {tuple(y.shape)}")
        if not torch.isfinite(y).all():
            raise BadInput("landmarks: contain NaN or Inf")
        n, three_d = len(y), y.shape[2] == 3
        cfg, eng = self.cfg, self.engine
        if identity is None:
            if not cfg.fit_identity:
                raise BadInput("identity: required unless fit_identity is on")
            identity = torch.zeros(n, 100)
        ident0 = torch.as_tensor(identity, dtype=torch.float32).reshape(n, 100)
        reg = regions146()
        iod = (y[:, reg.left_outer] - y[:, reg.right_outer]).norm(dim=-1)
        t0 = time.perf_counter()

        with torch.no_grad():   # start: frontal, centred on the landmarks, at the IOD-implied distance
            head_c = eng.face.landmarks(ident0, torch.zeros(n, 52), eng.sub).mean(1)
            if three_d:
                t_init = y.mean(1) - head_c
            else:
                cam = eng.cfg.camera
                dist = cam.focal * IOD_CM / iod
                cen = y.mean(1)
                t_init = torch.stack([(cen[:, 0] - cam.centre) * dist / cam.focal - head_c[:, 0],
                                      -(cen[:, 1] - cam.centre) * dist / cam.focal - head_c[:, 1],
                                      -dist - head_c[:, 2]], 1)
        n_id = 100 if cfg.fit_identity else 0

        fixed_id = None if n_id else eng.face.identity_part(ident0, eng.sub)

        def objective(z, idx, with_coeffs: bool):
            """Per-face objective of the faces ``idx`` (all when None)."""
            sel = (lambda a: a) if idx is None else (lambda a: a[idx])  # noqa: E731
            x, w, t, log_s = z[:, :51], z[:, 51:54], sel(t_init) + z[:, 54:57], z[:, 57]
            ident = sel(ident0) + z[:, 58:] if n_id else sel(ident0)
            part = None if fixed_id is None else (sel(fixed_id[0]), sel(fixed_id[1]))
            pred, _ = self._model(x if with_coeffs else torch.zeros_like(x), w, t, log_s, ident, three_d, part)
            yy, ii = sel(y), sel(iod)
            # squared error in % of the inter-ocular distance: O(1) values for the line search
            err = (((pred - yy) / ii[:, None, None] * 100) ** 2).sum(-1).mean(1) + 1e-2 * log_s ** 2
            if with_coeffs:
                err = err + cfg.rho * (torch.relu(-x) ** 2 + torch.relu(x - 1) ** 2).sum(1) \
                    + cfg.ridge * (x ** 2).sum(1) + cfg.l1 * x.clamp_min(0).sum(1)
                if n_id:
                    err = err + cfg.lambda_id * (z[:, 58:] ** 2).sum(1) / 100
            return err

        z = torch.zeros(n, 58 + n_id)
        z[:, 51:54] = 1e-3
        z = lbfgs_batched(lambda q, i: objective(q, i, False), z, iters=cfg.rigid_iters)
        z = lbfgs_batched(lambda q, i: objective(q, i, True), z, iters=cfg.iters)
        x, w, t, log_s = z[:, :51], z[:, 51:54], t_init + z[:, 54:57], z[:, 57]
        ident = ident0 + z[:, 58:] if n_id else ident0

        with torch.no_grad():
            pred, c = self._model(x.clamp(0, 1), w, t, log_s, ident, three_d)
            return FitResult(coeffs=c, rotation=axis_angle_to_matrix(w), translation=t.clone(),
                             scale=log_s.exp(), identity=ident.clone(), landmarks=pred,
                             seconds=time.perf_counter() - t0)
