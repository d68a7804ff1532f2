"""Synthetic data engine: identity + prior coefficients -> posed, projected landmarks.

Per sample: identity weights ~ N(0, 1) (100), coefficients from the
blendshape prior (52, MediaPipe order), the head rotated about ICT's origin
(uniform yaw +-45, pitch +-30, roll +-30 deg), placed so the inter-ocular
distance is 55-90 px (the whole face stays inside the crop) and the landmark centroid lies within +-12 px of the
crop centre, seen by a pinhole camera (focal 600 px, 256 x 256 crop; camera
looks down -z, image x right, y down). Landmarks come out in pixels; z of
``landmarks478`` is depth relative to the landmark centroid, in pixels at
the centroid's depth (smaller = nearer the camera, as MediaPipe's).

``rotation`` R and ``translation`` t map head to camera coordinates,
``p_cam = R p_head + t``; the projection is ``u = cx + f x / (-z)``,
``v = cy - f y / (-z)``. ICT is linear in identity and expression, so one
batch is one matrix product plus the iris rotation.
"""
from __future__ import annotations

import math
from functools import lru_cache
from dataclasses import asdict, dataclass, field
from typing import Iterator

import numpy as np
import torch

from models.face.face_model import FaceModel, face_model
from models.face.prior import BlendshapePrior, PriorConfig
from models.face.topology import subset146

HELDOUT_SEED_OFFSET = 1_000_003    # eval seeds never collide with training stream seeds 0..1e6
IOD_CM = 8.92   # ICT neutral, outer eye corners: converts a pixel IOD target into a distance


@dataclass
class CameraConfig:
    size: int = 256
    focal: float = 600.0

    @property
    def centre(self) -> float:
        return self.size / 2


@dataclass
class PoseConfig:
    yaw_deg: float = 45.0
    pitch_deg: float = 30.0
    roll_deg: float = 30.0
    iod_px: tuple[float, float] = (55.0, 90.0)
    shift_px: float = 12.0


@dataclass
class EngineConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    identity_std: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Batch:
    landmarks146: torch.Tensor          # (N, 146, 2) pixels
    coeffs: torch.Tensor                # (N, 52)
    rotation: torch.Tensor              # (N, 3, 3) head -> camera
    translation: torch.Tensor           # (N, 3)
    identity: torch.Tensor              # (N, 100)
    landmarks478: torch.Tensor | None = None   # (N, 478, 3) pixels + relative depth

    def __len__(self) -> int:
        return self.coeffs.shape[0]

    def to_numpy(self, camera: CameraConfig) -> dict[str, np.ndarray]:
        out = {k: v.numpy() for k, v in asdict_shallow(self).items() if v is not None}
        out["camera"] = np.array([camera.focal, camera.centre, camera.centre, camera.size], np.float32)
        return out


def asdict_shallow(b: Batch) -> dict:
    return {k: getattr(b, k) for k in b.__dataclass_fields__}


def euler_to_matrix(yaw: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """R = Rz(roll) Ry(yaw) Rx(pitch); yaw > 0 turns the face toward the subject's left (image right)."""
    cy, sy, cp, sp, cr, sr = yaw.cos(), yaw.sin(), pitch.cos(), pitch.sin(), roll.cos(), roll.sin()
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    rx = torch.stack([torch.stack([o, z, z], -1), torch.stack([z, cp, -sp], -1), torch.stack([z, sp, cp], -1)], -2)
    ry = torch.stack([torch.stack([cy, z, sy], -1), torch.stack([z, o, z], -1), torch.stack([-sy, z, cy], -1)], -2)
    rz = torch.stack([torch.stack([cr, -sr, z], -1), torch.stack([sr, cr, z], -1), torch.stack([z, z, o], -1)], -2)
    return rz @ ry @ rx


class DataEngine:
    def __init__(self, cfg: EngineConfig | None = None, face: FaceModel | None = None):
        self.cfg = cfg or EngineConfig()
        self.face = face or face_model()
        self.prior = BlendshapePrior(self.cfg.prior)
        self.sub = tuple(int(i) for i in subset146())

    # ---- geometry ------------------------------------------------------------------------
    def project(self, p_head: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
        """(N, K, 3) head points -> (N, K, 3): pixel x, pixel y, camera depth (cm, > 0)."""
        cam = self.cfg.camera
        pc = p_head @ rotation.transpose(1, 2) + translation[:, None]
        depth = -pc[..., 2]
        u = cam.centre + cam.focal * pc[..., 0] / depth
        v = cam.centre - cam.focal * pc[..., 1] / depth
        return torch.stack([u, v, depth], -1)

    def rebuild146(self, coeffs, identity, rotation, translation) -> torch.Tensor:
        """The 146 landmarks (pixels) of given coefficients on a sample's identity and pose (differentiable)."""
        return self.project(self.face.landmarks(identity, coeffs, self.sub), rotation, translation)[..., :2]

    def sample_pose(self, p_head: torch.Tensor, g: torch.Generator):
        n = p_head.shape[0]
        pc, cam = self.cfg.pose, self.cfg.camera
        u = lambda lim: (torch.rand(n, generator=g) * 2 - 1) * math.radians(lim)  # noqa: E731
        rot = euler_to_matrix(u(pc.yaw_deg), u(pc.pitch_deg), u(pc.roll_deg))
        lo, hi = pc.iod_px
        iod = lo + (hi - lo) * torch.rand(n, generator=g)
        dist = cam.focal * IOD_CM / iod
        shift = (torch.rand(n, 2, generator=g) * 2 - 1) * pc.shift_px
        c = (p_head @ rot.transpose(1, 2)).mean(1)
        t = torch.stack([shift[:, 0] * dist / cam.focal - c[:, 0],
                         -shift[:, 1] * dist / cam.focal - c[:, 1],
                         -dist - c[:, 2]], 1)
        return rot, t

    # ---- sampling ------------------------------------------------------------------------
    def sample(self, n: int, generator: torch.Generator, full: bool = False,
               coeffs: torch.Tensor | None = None, identity: torch.Tensor | None = None) -> Batch:
        g = generator
        if identity is None:
            identity = torch.randn(n, 100, generator=g) * self.cfg.identity_std
        if coeffs is None:
            coeffs = self.prior.sample(n, g)
        points = None if full else self.sub
        p_head = self.face.landmarks(identity, coeffs, points)
        rot, t = self.sample_pose(p_head if full else p_head, g)
        px = self.project(p_head, rot, t)
        if full:
            lm146 = px[:, list(self.sub), :2]
            depth = px[..., 2:]
            z = (depth - depth.mean(1, keepdim=True)) * self.cfg.camera.focal / depth.mean(1, keepdim=True)
            lm478 = torch.cat([px[..., :2], z], -1)
        else:
            lm146, lm478 = px[..., :2], None
        return Batch(lm146.contiguous(), coeffs, rot, t, identity, lm478)

    def stream(self, batch_size: int, seed: int, full: bool = False) -> Iterator[Batch]:
        g = torch.Generator().manual_seed(seed)
        while True:
            yield self.sample(batch_size, g, full=full)


@lru_cache(maxsize=1)
def shared_engine() -> DataEngine:
    """The default-config engine the tasks' held-out and calibration sets draw from (built once: the
    ICT head takes a second to load). Code that needs another configuration makes its own DataEngine."""
    return DataEngine()
