"""The real-time blendshape model: an MLP-Mixer over 146 2D landmarks.

Written for mobile export: static shapes, NCHW 1x1 convolutions, transposes,
a hand-written layer norm and ``x * sigmoid(1.702 x)`` (a GELU approximation),
so the TFLite file uses only classic builtin ops (CONV_2D, TRANSPOSE, MEAN,
RSQRT, SQRT, SQUARED_DIFFERENCE, SUB, MUL, ADD, LOGISTIC, RESHAPE) that
LiteRT/XNNPACK, ONNX Runtime and OpenCV DNN all read.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

N_LANDMARKS = 146
N_BLENDSHAPES = 52


@dataclass
class MixerConfig:
    tokens: int = 96
    channels: int = 64
    blocks: int = 4
    token_hidden: int = 192
    channel_hidden: int = 192
    head_channels: int = 16
    activation: str = "qgelu"  # "qgelu" (x*sigmoid(1.702x)) or "relu"

    def to_dict(self) -> dict:
        return asdict(self)


def _act(kind: str) -> nn.Module:
    if kind == "relu":
        return nn.ReLU()
    if kind == "qgelu":
        return QuickGELU()
    raise ValueError(f"unknown activation {kind!r} (use 'qgelu' or 'relu')")


class QuickGELU(nn.Module):
    """GELU approximation from classic ops (MUL + LOGISTIC); torch's GELU
    becomes an extended-op-code GELU in TFLite that OpenCV cannot read."""

    def forward(self, x):
        return x * torch.sigmoid(1.702 * x)


class ChannelNorm(nn.Module):
    """LayerNorm over dim 1 of an NCHW tensor, spelled out in MEAN/SUB/MUL/RSQRT."""

    def __init__(self, c: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1, c, 1, 1))
        self.bias = nn.Parameter(torch.zeros(1, c, 1, 1))
        self.eps = eps

    def forward(self, x):
        mu = x.mean(dim=1, keepdim=True)
        d = x - mu
        var = (d * d).mean(dim=1, keepdim=True)
        return d * torch.rsqrt(var + self.eps) * self.weight + self.bias


class Mlp(nn.Module):
    """Two 1x1 convolutions over dim 1 of (B, C, 1, T).

    In training mode the same weights run as matmuls on (B, T, C), which is
    twice as fast in torch on CPU; eval mode (the reference and every export)
    runs the convolutions. The two paths agree to float rounding."""

    def __init__(self, c: int, hidden: int, act: str):
        super().__init__()
        self.fc1 = nn.Conv2d(c, hidden, 1)
        self.act = _act(act)
        self.fc2 = nn.Conv2d(hidden, c, 1)

    def forward(self, x):
        if not self.training:
            return self.fc2(self.act(self.fc1(x)))
        y = x.squeeze(2).transpose(1, 2)
        y = nn.functional.linear(y, self.fc1.weight.flatten(1), self.fc1.bias)
        y = nn.functional.linear(self.act(y), self.fc2.weight.flatten(1), self.fc2.bias)
        return y.transpose(1, 2).unsqueeze(2)


class MixerBlock(nn.Module):
    """x: (B, C, 1, T). Token mixing works on (B, T, 1, C), channel mixing on (B, C, 1, T)."""

    def __init__(self, cfg: MixerConfig):
        super().__init__()
        self.norm1 = ChannelNorm(cfg.channels)
        self.token_mlp = Mlp(cfg.tokens, cfg.token_hidden, cfg.activation)
        self.norm2 = ChannelNorm(cfg.channels)
        self.channel_mlp = Mlp(cfg.channels, cfg.channel_hidden, cfg.activation)

    def forward(self, x):
        y = self.norm1(x).permute(0, 3, 2, 1)          # (B, T, 1, C)
        x = x + self.token_mlp(y).permute(0, 3, 2, 1)  # back to (B, C, 1, T)
        return x + self.channel_mlp(self.norm2(x))


class BlendshapeMixer(nn.Module):
    """(B, 146, 2) landmarks in pixels -> blendshapes (B, 52) in [0, 1], rotation6d (B, 6).

    The model normalizes its own input (centroid, mean distance to it), so it
    is invariant to translation and overall scale, as MediaPipe's model is.
    rotation6d holds the first two columns of the head rotation matrix
    (camera-from-head), column-major: (r00, r10, r20, r01, r11, r21).
    """

    def __init__(self, cfg: MixerConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or MixerConfig()
        self.embed_points = nn.Conv2d(N_LANDMARKS, cfg.tokens, 1)   # 146 points -> T tokens
        self.embed_channels = nn.Conv2d(2, cfg.channels, 1)          # (x, y) -> C channels
        self.blocks = nn.Sequential(*[MixerBlock(cfg) for _ in range(cfg.blocks)])
        self.norm = ChannelNorm(cfg.channels)
        self.coef_reduce = nn.Conv2d(cfg.channels, cfg.head_channels, 1)
        self.coef_head = nn.Conv2d(cfg.head_channels, N_BLENDSHAPES, (1, cfg.tokens))
        self.rot_reduce = nn.Conv2d(cfg.channels, cfg.head_channels, 1)
        self.rot_head = nn.Conv2d(cfg.head_channels, 6, (1, cfg.tokens))
        self.act = _act(cfg.activation)

    @staticmethod
    def normalize(landmarks: torch.Tensor) -> torch.Tensor:
        c = landmarks.mean(dim=1, keepdim=True)
        d = landmarks - c
        scale = torch.sqrt((d * d).sum(dim=2, keepdim=True) + 1e-12).mean(dim=1, keepdim=True)
        return d / scale

    def forward(self, landmarks: torch.Tensor):
        b = landmarks.shape[0]
        x = self.normalize(landmarks).reshape(b, N_LANDMARKS, 1, 2)
        x = self.embed_points(x)                         # (B, T, 1, 2)
        x = self.embed_channels(x.permute(0, 3, 2, 1))   # (B, C, 1, T)
        x = self.norm(self.blocks(x))
        coef = torch.sigmoid(self.coef_head(self.act(self.coef_reduce(x)))).reshape(b, N_BLENDSHAPES)
        rot = self.rot_head(self.act(self.rot_reduce(x))).reshape(b, 6)
        return coef, rot


def flops_per_sample(cfg: MixerConfig) -> int:
    """Multiply-adds x 2 of the convolutions (the norms and activations are a rounding error)."""
    t, c = cfg.tokens, cfg.channels
    macs = N_LANDMARKS * t * 2 + 2 * c * t
    macs += cfg.blocks * (2 * t * cfg.token_hidden * c + 2 * c * cfg.channel_hidden * t)
    macs += 2 * (c * cfg.head_channels * t) + cfg.head_channels * t * (N_BLENDSHAPES + 6)
    return 2 * macs


def rotation_from_6d(r6: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt: (B, 6) -> (B, 3, 3), columns a1, a2, a1 x a2."""
    a1, a2 = r6[:, 0:3], r6[:, 3:6]
    b1 = nn.functional.normalize(a1, dim=1)
    b2 = nn.functional.normalize(a2 - (b1 * a2).sum(1, keepdim=True) * b1, dim=1)
    b3 = torch.cross(b1, b2, dim=1)
    return torch.stack([b1, b2, b3], dim=2)
