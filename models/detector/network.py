"""The face detector: a BlazeFace-like single-shot network over a 128x128 image -> 896 anchors.

Input ``image`` [B, 128, 128, 3] float32 in [0, 1] (NHWC, as the landmark model's). Backbone (Bazarevsky
et al. 2019, BlazeFace): a 5x5 stride-2 conv, then BlazeBlocks (5x5 depthwise + 1x1 pointwise, residual;
at stride 2 the shortcut is a 2x2 max-pool, and channels grow by zero-padding the shortcut) down to a
16x16 and an 8x8 map. Heads: 1x1 convs, 2 anchors per 16x16 cell and 6 per 8x8 cell (``anchors.py``).
Outputs (MediaPipe's names): ``regressors`` [B, 896, 4] raw box offsets (decoded by
``models.detector.anchors.decode``) and ``classificators`` [B, 896, 1] logits. Decoding stays out of
the graph, as in MediaPipe, so the quantized variants only carry conv outputs.

Conv, BatchNorm (folded at export), ReLU, max-pool, pad, add, transpose, reshape, concat only.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from models.detector.anchors import ANCHORS_PER_CELL, N_ANCHORS, SIZE

# (output channels, stride) per BlazeBlock; the 16x16 head reads after BLOCKS_16, the 8x8 head at the end
BLOCKS = ((24, 1), (28, 1), (32, 2), (36, 1), (42, 1), (48, 2), (56, 1), (64, 1), (72, 1), (80, 1), (88, 1),
          (96, 2), (96, 1), (96, 1), (96, 1), (96, 1))


@dataclass
class DetectorConfig:
    width: float = 1.0            # channel multiplier of BLOCKS
    blocks: tuple = BLOCKS

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blocks"] = [list(b) for b in self.blocks]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DetectorConfig":
        return cls(width=d["width"], blocks=tuple(tuple(b) for b in d["blocks"]))


class BlazeBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.stride, self.pad = stride, cout - cin
        self.dw = nn.Conv2d(cin, cin, 5, stride, 2, groups=cin, bias=False)
        self.bn1 = nn.BatchNorm2d(cin)
        self.pw = nn.Conv2d(cin, cout, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.act = nn.ReLU()

    def forward(self, x):
        h = self.bn2(self.pw(self.bn1(self.dw(x))))
        s = F.max_pool2d(x, 2) if self.stride == 2 else x
        if self.pad:
            s = F.pad(s, (0, 0, 0, 0, 0, self.pad))
        return self.act(h + s)


class FaceDetector(nn.Module):
    def __init__(self, cfg: DetectorConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or DetectorConfig()
        ch = lambda c: max(8, int(round(c * cfg.width / 4)) * 4)  # noqa: E731
        c = ch(24)
        self.stem = nn.Sequential(nn.Conv2d(3, c, 5, 2, 2, bias=False), nn.BatchNorm2d(c), nn.ReLU())
        blocks, split = [], None
        for i, (out, s) in enumerate(cfg.blocks):
            if s == 2 and split is None and i > 0 and sum(b[1] == 2 for b in cfg.blocks[:i]) == 2:
                split = len(blocks)                  # the third stride-2 block leaves the 16x16 map
            blocks.append(BlazeBlock(c, ch(out), s))
            c = ch(out)
            if split is None:
                c16 = c
        self.to16 = nn.Sequential(*blocks[:split])
        self.to8 = nn.Sequential(*blocks[split:])
        a16, a8 = ANCHORS_PER_CELL
        self.cls16, self.reg16 = nn.Conv2d(c16, a16, 1), nn.Conv2d(c16, a16 * 4, 1)
        self.cls8, self.reg8 = nn.Conv2d(c, a8, 1), nn.Conv2d(c, a8 * 4, 1)
        for m in (self.cls16, self.cls8):
            nn.init.constant_(m.bias, -4.6)          # prior p = 0.01: the focal loss starts stable
        for m in (self.reg16, self.reg8):
            nn.init.normal_(m.weight, std=1e-3)
            nn.init.zeros_(m.bias)

    @staticmethod
    def _flat(x: torch.Tensor, k: int) -> torch.Tensor:
        b = x.shape[0]
        return x.permute(0, 2, 3, 1).reshape(b, -1, k)    # (B, H*W*anchors, k): cell-major, anchors inner

    def forward(self, image: torch.Tensor):
        x = self.stem(image.permute(0, 3, 1, 2) * 2.0 - 1.0)
        f16 = self.to16(x)
        f8 = self.to8(f16)
        reg = torch.cat([self._flat(self.reg16(f16), 4), self._flat(self.reg8(f8), 4)], 1)
        cls = torch.cat([self._flat(self.cls16(f16), 1), self._flat(self.cls8(f8), 1)], 1)
        return reg, cls


def flops(m: nn.Module) -> int:
    from models.landmarks.network import flops as conv_flops
    return conv_flops(m, SIZE)


assert N_ANCHORS == 16 * 16 * ANCHORS_PER_CELL[0] + 8 * 8 * ANCHORS_PER_CELL[1]
