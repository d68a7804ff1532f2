"""Blendshape prior: plausible random ARKit coefficient vectors, vectorized in torch.

Follows the paper's recipe. The face is split into independent regions —
mouth, eyes (blink/squint/wide), gaze, brows, cheeks/nose — each active with
its own probability. Left/right pairs are activated symmetrically (same
value) or independently. The mouth combines 1..``max_mouth`` of the basic
mouth expressions in ``MOUTH_BASICS`` at once. Conflicts are resolved:
mouthClose <= jawOpen (ICT's mouthClose is a corrective for an open jaw),
jawLeft/jawRight and mouthLeft/mouthRight exclusive, eyeWide excludes
eyeBlink and eyeSquint on its side, browDown excludes browOuterUp on its
side, gaze is one direction per axis (In xor Out, Up xor Down) and conjugate
(both eyes look the same way, with a little vergence jitter). A share of
samples is exactly neutral and another near-neutral (all values small).
Output order is MediaPipe's 52 names; ``_neutral`` = 1 - max(other 51).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from models.face.topology import blendshape_names

_SIDES = ("Left", "Right")

# each basic mouth expression: a list of alternatives (one is picked), each a list of names;
# a name ending in "*" is a Left/Right pair
MOUTH_BASICS: list[list[list[str]]] = [
    [["jawOpen"]],
    [["jawForward"]],
    [["jawLeft"], ["jawRight"]],
    [["mouthLeft"], ["mouthRight"]],
    [["mouthSmile*"]],
    [["mouthFrown*"]],
    [["mouthDimple*"]],
    [["mouthStretch*"]],
    [["mouthPress*"]],
    [["mouthLowerDown*"]],
    [["mouthUpperUp*"]],
    [["mouthPucker"]],
    [["mouthFunnel"]],
    [["mouthRollLower"], ["mouthRollUpper"], ["mouthRollLower", "mouthRollUpper"]],
    [["mouthShrugLower"], ["mouthShrugUpper"], ["mouthShrugLower", "mouthShrugUpper"]],
    [["jawOpen", "mouthClose"]],
]


@dataclass
class PriorConfig:
    p_neutral: float = 0.05        # exactly neutral
    p_near_neutral: float = 0.10   # every value scaled into [0, near_neutral_max]
    near_neutral_max: float = 0.15
    p_mouth: float = 0.75
    max_mouth: int = 4
    p_eyes: float = 0.5
    p_gaze: float = 0.6
    p_brows: float = 0.5
    p_cheeks: float = 0.35
    p_symmetric: float = 0.5       # L/R pair gets one value (else independent)
    p_side_active: float = 0.75    # independent pair: each side active with this probability
    p_isolated: float = 0.0        # one blendshape (or a symmetric L/R pair) alone at U(0, 1); training-only
    p_teeth: float = 0.0           # mouth replaced by a smile that bares the teeth (``teeth_smile``); training-only

    def to_dict(self) -> dict:
        return asdict(self)


class BlendshapePrior:
    def __init__(self, cfg: PriorConfig | None = None):
        self.cfg = cfg or PriorConfig()
        self.names = blendshape_names()
        self.idx = {n: i for i, n in enumerate(self.names)}

    def _pair(self, c, name, on, g):
        """Set a Left/Right pair where ``on`` (N,) is true: symmetric or independent."""
        n = on.shape[0]
        sym = torch.rand(n, generator=g) < self.cfg.p_symmetric
        v = torch.rand(n, 2, generator=g)
        side = torch.rand(n, 2, generator=g) < self.cfg.p_side_active
        side[~side.any(1), torch.randint(0, 2, (n,), generator=g)[~side.any(1)]] = True
        v = torch.where(sym[:, None], v[:, :1].expand(-1, 2), v * side)
        for k, s in enumerate(_SIDES):
            i = self.idx[name + s]
            c[:, i] = torch.where(on, v[:, k], c[:, i])

    def _set(self, c, name, on, g):
        if name.endswith("*"):
            self._pair(c, name[:-1], on, g)
        else:
            c[:, self.idx[name]] = torch.where(on, torch.rand(on.shape[0], generator=g), c[:, self.idx[name]])

    def teeth_smile(self, c: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        """``c`` with its mouth replaced by a smile that bares the teeth (mouthSmile 0.5-1, mouthUpperUp 0.4-0.9,
        mouthLowerDown 0.3-0.8 on both sides, jawOpen 0-0.15, mouthClose 0), the rest kept. The random mix of
        1-4 mouth shapes rarely draws it; real photos often show it (the astronaut's smile)."""
        c, n = c.clone(), c.shape[0]
        u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g)  # noqa: E731
        for s in _SIDES:
            c[:, self.idx["mouthSmile" + s]] = u(0.5, 1.0)
            c[:, self.idx["mouthUpperUp" + s]] = u(0.4, 0.9)
            c[:, self.idx["mouthLowerDown" + s]] = u(0.3, 0.8)
        c[:, self.idx["jawOpen"]] = u(0.0, 0.15)
        c[:, self.idx["mouthClose"]] = 0
        c[:, 0] = 1.0 - c[:, 1:].max(1).values
        return c

    def _isolated(self, n: int, g: torch.Generator) -> torch.Tensor:
        """One of the 51 shapes alone (half of the L/R ones with their twin at the same value): the
        prior's mixtures rarely show a weak shape on its own, so without these a model shrinks it."""
        c = torch.zeros(n, len(self.names))
        k = torch.randint(1, len(self.names), (n,), generator=g)
        v = torch.rand(n, generator=g)
        c[torch.arange(n), k] = v
        twin = torch.tensor([self.idx.get(self._twin(nm), i) for i, nm in enumerate(self.names)])[k]
        both = torch.rand(n, generator=g) < 0.5
        c[torch.arange(n)[both], twin[both]] = v[both]
        return c

    @staticmethod
    def _twin(name: str) -> str:
        for a, b in (("Left", "Right"), ("Right", "Left")):
            if name.endswith(a):
                return name[: -len(a)] + b
        return name

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        g, cfg = generator, self.cfg
        c = torch.zeros(n, len(self.names))
        rnd = lambda: torch.rand(n, generator=g)  # noqa: E731

        # mouth: 1..max_mouth distinct basic expressions
        mouth = rnd() < cfg.p_mouth
        k = torch.randint(1, cfg.max_mouth + 1, (n,), generator=g)
        order = torch.rand(n, len(MOUTH_BASICS), generator=g).argsort(1)
        chosen = torch.zeros(n, len(MOUTH_BASICS), dtype=torch.bool)
        chosen.scatter_(1, order, torch.arange(len(MOUTH_BASICS)).expand(n, -1) < k[:, None])
        chosen &= mouth[:, None]
        for j, alts in enumerate(MOUTH_BASICS):
            pick = torch.randint(0, len(alts), (n,), generator=g)
            for a, names in enumerate(alts):
                on = chosen[:, j] & (pick == a)
                for name in names:
                    self._set(c, name, on, g)
        jo, mc = self.idx["jawOpen"], self.idx["mouthClose"]
        c[:, mc] = torch.minimum(c[:, mc], c[:, jo])

        # eyes: per side blink(+squint) or wide
        eyes = rnd() < cfg.p_eyes
        self._set(c, "eyeBlink*", eyes & (rnd() < 0.6), g)
        self._set(c, "eyeSquint*", eyes & (rnd() < 0.4), g)
        self._set(c, "eyeWide*", eyes & (rnd() < 0.3), g)
        for s in _SIDES:
            w, bl, sq = (self.idx[x + s] for x in ("eyeWide", "eyeBlink", "eyeSquint"))
            clash = (c[:, w] > 0) & ((c[:, bl] > 0) | (c[:, sq] > 0))
            keep_wide = clash & (rnd() < 0.5)
            c[:, w] = torch.where(clash & ~keep_wide, 0.0, c[:, w])
            c[:, bl] = torch.where(keep_wide, 0.0, c[:, bl])
            c[:, sq] = torch.where(keep_wide, 0.0, c[:, sq])

        # gaze: h > 0 looks toward the subject's left, v > 0 up; conjugate with vergence jitter
        gaze = rnd() < cfg.p_gaze
        h = (torch.rand(n, generator=g) * 2 - 1) * gaze
        v = (torch.rand(n, generator=g) * 2 - 1) * gaze * (rnd() < 0.7)
        jit = (torch.rand(n, 2, generator=g) - 0.5) * 0.2 * gaze[:, None]
        for k_, s in enumerate(_SIDES):
            hs = (h + jit[:, k_]).clamp(-1, 1)
            out_dir = 1.0 if s == "Left" else -1.0   # subject's left eye looks out toward +h
            c[:, self.idx["eyeLookOut" + s]] = (out_dir * hs).clamp(min=0)
            c[:, self.idx["eyeLookIn" + s]] = (-out_dir * hs).clamp(min=0)
            c[:, self.idx["eyeLookUp" + s]] = v.clamp(min=0)
            c[:, self.idx["eyeLookDown" + s]] = (-v).clamp(min=0)

        # brows: per side down xor outer-up; inner-up independent
        brows = rnd() < cfg.p_brows
        down = brows & (rnd() < 0.4)
        self._set(c, "browDown*", down, g)
        self._set(c, "browOuterUp*", brows & ~down & (rnd() < 0.6), g)
        self._set(c, "browInnerUp", brows & (rnd() < 0.5), g)

        cheeks = rnd() < cfg.p_cheeks
        self._set(c, "cheekPuff", cheeks & (rnd() < 0.4), g)
        self._set(c, "cheekSquint*", cheeks & (rnd() < 0.5), g)
        self._set(c, "noseSneer*", cheeks & (rnd() < 0.5), g)

        u = rnd()
        c = torch.where((u < cfg.p_neutral)[:, None], 0.0, c)
        near = (u >= cfg.p_neutral) & (u < cfg.p_neutral + cfg.p_near_neutral)
        c = torch.where(near[:, None], c * cfg.near_neutral_max, c)
        if cfg.p_isolated:
            c = torch.where((rnd() < cfg.p_isolated)[:, None], self._isolated(n, g), c)
        if cfg.p_teeth:
            c = torch.where((rnd() < cfg.p_teeth)[:, None], self.teeth_smile(c, g), c)
        c[:, 0] = 1.0 - c[:, 1:].max(1).values
        return c
