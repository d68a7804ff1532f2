"""The face landmark model: MobileNetV2 over a 256x256 face crop -> 478 landmarks (x, y, z).

Input ``image`` [B, 256, 256, 3] float32 in [0, 1] (NHWC, as MediaPipe's);
the model transposes to NCHW itself. Inverted residual blocks (Sandler et al.
2018: 1x1 expand, 3x3 depthwise, 1x1 linear projection, residual when the
shape allows) take the crop down to 8x8; a 1x1 conv and a stride-2 3x3 conv
reach a 4x4 map, and a fully connected head (a 4x4 "valid" convolution, the
same matrix as a Linear over the flattened map) regresses 478 x 3 numbers.
Output ``landmarks`` [B, 478, 3]: x, y in crop pixels, z relative depth in
pixels (the data engine's convention), made by a fixed scale/offset.

Only conv, ReLU6 (clip), add, mul, transpose and reshape: every export target
(ONNX Runtime, LiteRT/XNNPACK, OpenCV DNN) reads them. BatchNorm folds into the
convolutions at export (eval mode).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

N_MESH = 478
SIZE = 256

# (expansion t, output channels c, repeats n, first stride s): MobileNetV2's table, repeats trimmed
STAGES = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 3, 2), (6, 96, 2, 1), (6, 160, 2, 2), (6, 320, 1, 1))


@dataclass
class LandmarkConfig:
    width: float = 0.35           # MobileNetV2 width multiplier
    head_channels: int = 64       # channels of the 4x4 map the FC head reads
    stages: tuple = STAGES

    def to_dict(self) -> dict:
        d = asdict(self)
        d["stages"] = [list(s) for s in self.stages]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "LandmarkConfig":
        return cls(width=d["width"], head_channels=d["head_channels"], stages=tuple(tuple(s) for s in d["stages"]))


def _ch(c: float, divisor: int = 8) -> int:
    """Round channels to a multiple of 8, never more than 10 % below (MobileNet's rule)."""
    v = max(divisor, int(c + divisor / 2) // divisor * divisor)
    return v + divisor if v < 0.9 * c else v


def conv_bn(cin: int, cout: int, k: int, stride: int = 1, groups: int = 1, act: bool = True) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU6())
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expand: int):
        super().__init__()
        hidden = cin * expand
        layers = [conv_bn(cin, hidden, 1)] if expand != 1 else []
        layers += [conv_bn(hidden, hidden, 3, stride, groups=hidden), conv_bn(hidden, cout, 1, act=False)]
        self.body = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        return x + self.body(x) if self.residual else self.body(x)


def add_head(net: nn.Module, c: int, head_channels: int) -> None:
    """The landmark head on ``net`` (v1's and v2's): 1x1 to ``head_channels``, a 3x3 stride-2 conv to 4x4, a 4x4
    "fully connected" conv to 478 x 3, scaled to crop pixels. Attribute names are the shipped weights' keys."""
    net.reduce = conv_bn(c, head_channels, 1)
    net.down = conv_bn(head_channels, head_channels, 3, 2)
    side = SIZE // 64
    net.fc = nn.Conv2d(head_channels, N_MESH * 3, side)        # fully connected over the 4x4 map
    net.register_buffer("scale", torch.tensor([SIZE / 2, SIZE / 2, SIZE / 2]), persistent=False)
    net.register_buffer("offset", torch.tensor([SIZE / 2, SIZE / 2, 0.0]), persistent=False)
    nn.init.zeros_(net.fc.bias)
    nn.init.normal_(net.fc.weight, std=1e-3)


def head_forward(net: nn.Module, image: torch.Tensor):
    """(landmarks (B, 478, 3) in crop pixels,) of an NHWC [0, 1] image through ``net.features`` and the head."""
    b = image.shape[0]
    x = image.permute(0, 3, 1, 2) * 2.0 - 1.0
    x = net.down(net.reduce(net.features(x)))
    y = net.fc(x).reshape(b, N_MESH, 3)
    return (y * net.scale + net.offset,)


class LandmarkNet(nn.Module):
    def __init__(self, cfg: LandmarkConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or LandmarkConfig()
        c = _ch(32 * cfg.width)
        layers = [conv_bn(3, c, 3, 2)]
        for t, ch, n, s in cfg.stages:
            out = _ch(ch * cfg.width)
            for i in range(n):
                layers.append(InvertedResidual(c, out, s if i == 0 else 1, t))
                c = out
        self.features = nn.Sequential(*layers)
        add_head(self, c, cfg.head_channels)

    def forward(self, image: torch.Tensor):
        return head_forward(self, image)



def flops(m: nn.Module, size: int = SIZE) -> int:
    """Multiply-adds x 2 of the convolutions for one image (BatchNorm folds away; ReLU/add are negligible)."""
    total = 0

    def hook(mod, _inp, out):
        nonlocal total
        k = mod.kernel_size[0] * mod.kernel_size[1] * mod.in_channels // mod.groups
        total += 2 * k * out.numel()

    hs = [mod.register_forward_hook(hook) for mod in m.modules() if isinstance(mod, nn.Conv2d)]
    was = m.training
    m.eval()
    with torch.no_grad():
        m(torch.zeros(1, size, size, 3))
    m.train(was)
    for h in hs:
        h.remove()
    return total
