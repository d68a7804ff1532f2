"""Landmark model v2: a network laid out for XNNPACK int8 and fp32 on one or two CPU cores.

Same contract as v1 (``models.landmarks.network``): input ``image`` [B, 256, 256, 3] float32 in [0, 1] (NHWC),
output ``landmarks`` [B, 478, 3] (x, y in crop pixels, z relative depth), the same 4x4 fully connected head
and fixed scale/offset, so the task, the harness's export/validate/bench and the trainer treat it as v1.

What differs, and why (v1's int8-static file runs at 1.27x its fp32 file on AVX2, 0.89-1.15x on AVX-512 VNNI):
- the early, high-resolution stages are fused inverted residuals (EfficientNetV2's Fused-MBConv, Tan & Le 2021;
  MobileDets, Xiong et al. 2021): one full 3x3 convolution (expand, or straight to the output when ``expand``
  is 1) and a 1x1 projection, in place of 1x1 expand + 3x3 depthwise + 1x1 projection. A full convolution is a
  GEMM, where int8 pays; v1's 8-24-channel depthwise stages are memory-bound and int8 depthwise is slower there.
- fewer, wider depthwise stages after them (the chosen layout, ``FUSED4``, has none: fused to the end), every
  channel count a multiple of 16 (XNNPACK's int8 GEMM tiles
  take channels in groups of 8/16 on AVX2 and 16 on AVX-512; v1 has 8-channel tensors).
- only conv, ReLU6, add, transpose, reshape (as v1), so every export target reads it and BatchNorm folds away.

A block is ``(kind, expand, channels, repeats, stride)`` with kind ``fused`` or ``mb`` (MobileNetV2's
inverted residual); a residual joins a block whose stride is 1 and whose input and output channels agree.
``CANDIDATES`` are the layouts the proxy measured (``research/landmark_v2_proxy.py``); ``LandmarkV2Config()``
is the one the proxy's rule chose on a quiet machine (its table: docs/results.md, "Landmark model v2").
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from models.landmarks.network import SIZE, add_head, conv_bn, head_forward

# (kind, expand, channels, repeats, first stride); resolution after the 3x3 stride-2 stem: 128
FUSED2 = (("fused", 1, 32, 1, 2), ("fused", 2, 48, 1, 2), ("mb", 4, 64, 3, 2), ("mb", 4, 128, 3, 2))
FUSED1 = (("fused", 1, 32, 1, 2), ("mb", 3, 48, 2, 2), ("mb", 4, 96, 2, 2), ("mb", 4, 128, 2, 2))
FUSED3 = (("fused", 1, 32, 1, 2), ("fused", 2, 48, 1, 2), ("fused", 2, 64, 2, 2), ("mb", 4, 128, 2, 2))
# fused to the end, no depthwise at all: added after the first proxy run showed int8 depthwise at 2-4x its fp32
# time on AVX2 (XNNPACK's int8 depthwise kernel widens to 16 bits with no VNNI), and full 3x3 convolutions at
# 8x8 cost few FLOPs
FUSED4 = (("fused", 1, 32, 1, 2), ("fused", 2, 48, 1, 2), ("fused", 2, 64, 2, 2), ("fused", 1, 128, 2, 2))
CANDIDATES = {"fused2": FUSED2, "fused1": FUSED1, "fused3": FUSED3, "fused4": FUSED4}


@dataclass
class LandmarkV2Config:
    stem: int = 16                # channels of the 3x3 stride-2 stem (128x128)
    head_channels: int = 64       # channels of the 4x4 map the fully connected head reads
    blocks: tuple = FUSED4        # the proxy's choice: the lowest fp32 time (no layout met int8 / fp32 <= 1 on AVX2)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blocks"] = [list(b) for b in self.blocks]
        return {"arch": "v2", **d}

    @classmethod
    def from_dict(cls, d: dict) -> "LandmarkV2Config":
        return cls(stem=d["stem"], head_channels=d["head_channels"], blocks=tuple(tuple(b) for b in d["blocks"]))

    @classmethod
    def candidate(cls, name: str) -> "LandmarkV2Config":
        if name not in CANDIDATES:
            raise KeyError(f"unknown v2 candidate {name!r}; known: {', '.join(CANDIDATES)}")
        return cls(blocks=CANDIDATES[name])


class FusedMBConv(nn.Module):
    """A full 3x3 convolution (to ``cin * expand`` channels, or straight to ``cout`` when ``expand`` is 1), then
    a linear 1x1 projection; residual when the stride is 1 and the shape holds."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int):
        super().__init__()
        if expand == 1:
            layers = [conv_bn(cin, cout, 3, stride)]
        else:
            layers = [conv_bn(cin, cin * expand, 3, stride), conv_bn(cin * expand, cout, 1, act=False)]
        self.body = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        return x + self.body(x) if self.residual else self.body(x)


class MBConv(nn.Module):
    """MobileNetV2's inverted residual: 1x1 expand, 3x3 depthwise, linear 1x1 projection."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int):
        super().__init__()
        hidden = cin * expand
        self.body = nn.Sequential(conv_bn(cin, hidden, 1), conv_bn(hidden, hidden, 3, stride, groups=hidden),
                                  conv_bn(hidden, cout, 1, act=False))
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        return x + self.body(x) if self.residual else self.body(x)


BLOCKS = {"fused": FusedMBConv, "mb": MBConv}


class LandmarkNetV2(nn.Module):
    def __init__(self, cfg: LandmarkV2Config | None = None):
        super().__init__()
        self.cfg = cfg = cfg or LandmarkV2Config()
        c = cfg.stem
        layers = [conv_bn(3, c, 3, 2)]
        stride = 2
        for kind, expand, ch, n, s in cfg.blocks:
            if kind not in BLOCKS:
                raise ValueError(f"block kind {kind!r}: expected one of {', '.join(BLOCKS)}")
            for i in range(n):
                layers.append(BLOCKS[kind](c, ch, s if i == 0 else 1, expand))
                c = ch
            stride *= s
        if stride != SIZE // 8:
            raise ValueError(f"blocks reach a {SIZE // stride}x{SIZE // stride} map; the head needs 8x8")
        self.features = nn.Sequential(*layers)
        add_head(self, c, cfg.head_channels)

    def forward(self, image: torch.Tensor):
        return head_forward(self, image)


def build_network(cfg) -> nn.Module:
    """The landmark network a model config describes: v2 for a ``LandmarkV2Config``, else v1's ``LandmarkNet``."""
    from models.landmarks.network import LandmarkNet
    return LandmarkNetV2(cfg) if isinstance(cfg, LandmarkV2Config) else LandmarkNet(cfg)
