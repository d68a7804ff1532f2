"""Another landmark model's placement of the 146 points, mapped into ours before the blendshape model.

Our blendshape model learnt our landmark definition (ICT vertices registered to MediaPipe's mesh). Another
landmark model (MediaPipe's) places the same points its own way, and the blendshape model reads the difference as
expressions (``research/definition_adapter.py``: on photos r 0.24 with MediaPipe's own pipeline). A
``DefinitionAdapter`` is a ridge-regressed linear map from that model's 146 points to the renders' true points,
fitted on renders the other model was run on, in a frame centred on the points' mean and scaled by their
eye-corner distance (so it holds at any crop size); r 0.64 with it on the photos.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models.errors import BadInput
from models.face.data_engine import HELDOUT_SEED_OFFSET

# the renders an adapter is fitted on: seeds apart from the test, validation and calibration sets
FIT_SEED_OFFSET = 7 * HELDOUT_SEED_OFFSET
FIT_N = 768


def frame(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 146, 2) -> the points centred on their mean and divided by their eye-corner distance; centre; scale."""
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, subset146
    sub = list(map(int, subset146()))
    le, re_ = sub.index(LEFT_EYE_OUTER), sub.index(RIGHT_EYE_OUTER)
    c = p.mean(1, keepdims=True)
    s = np.maximum(np.linalg.norm(p[:, le] - p[:, re_], axis=1), 1e-6)[:, None, None]
    return (p - c) / s, c, s


class DefinitionAdapter:
    """Their 146 points -> ours: ``kind`` "linear" (ridge, ``lam`` x N on the diagonal) or "offset" (the mean
    per-point difference only). ``source``: what it was fitted for (a file's sha256), kept in the saved file."""

    def __init__(self, kind: str = "linear", lam: float = 1e-3, source: str = ""):
        if kind not in ("linear", "offset"):
            raise BadInput(f"definition adapter kind {kind!r}: linear or offset")
        self.kind, self.lam, self.source = kind, lam, source
        self.w = self.mx = self.my = None

    def fit(self, theirs: np.ndarray, ours: np.ndarray) -> "DefinitionAdapter":
        """``theirs``, ``ours``: (N, 146, 2) points of the same faces."""
        x, c, s = frame(np.asarray(theirs, np.float64))
        y = (np.asarray(ours, np.float64) - c) / s
        xf, yf = x.reshape(len(x), -1), y.reshape(len(y), -1)
        if self.kind == "offset":
            self.w, self.mx, self.my = None, np.zeros(xf.shape[1]), (yf - xf).mean(0)
        else:
            self.mx, self.my = xf.mean(0), yf.mean(0)
            a = xf - self.mx
            self.w = np.linalg.solve(a.T @ a + self.lam * len(a) * np.eye(a.shape[1]), a.T @ (yf - self.my))
        return self

    def __call__(self, theirs: np.ndarray) -> np.ndarray:
        """(N, 146, 2) -> (N, 146, 2) float32 in our placement, same pixels and scale as given."""
        if self.my is None:
            raise BadInput("definition adapter: not fitted")
        x, c, s = frame(np.asarray(theirs, np.float64))
        xf = x.reshape(len(x), -1)
        yf = xf + self.my if self.w is None else (xf - self.mx) @ self.w + self.my
        return (yf.reshape(x.shape) * s + c).astype(np.float32)

    def save(self, path: str | Path) -> Path:
        from models.atomic import atomic_open
        with atomic_open(path) as f:
            np.savez(f, kind=np.array(self.kind), lam=np.array(self.lam), source=np.array(self.source),
                     w=self.w if self.w is not None else np.zeros(0), mx=self.mx, my=self.my)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> "DefinitionAdapter":
        try:
            with np.load(path) as z:
                a = cls(str(z["kind"]), float(z["lam"]), str(z["source"]))
                a.w = z["w"] if z["w"].size else None
                a.mx, a.my = z["mx"], z["my"]
        except (OSError, ValueError, KeyError) as e:
            raise BadInput(f"{path}: not a definition adapter (an .npz of kind, lam, source, w, mx, my; "
                           f"reading it: {type(e).__name__})") from None
        if a.my.shape != (292,) or (a.w is not None and a.w.shape != (292, 292)):
            raise BadInput(f"{path}: definition adapter of the wrong size")
        return a


def fit_points(predict, n: int = FIT_N) -> tuple[np.ndarray, np.ndarray]:
    """(the predictor's, the true) (n, 146, 2) points on ``n`` plain renders (tracked crops, their own seeds);
    ``predict``: a (1, 256, 256, 3) crop -> (478, 3) crop pixels."""
    from models.face.topology import subset146
    from models.landmarks.task import render_set
    sub = subset146()
    imgs, lms = render_set(n, FIT_SEED_OFFSET, augment=False, tracked=True)
    theirs = np.stack([np.asarray(predict(imgs[i:i + 1]), np.float32).reshape(478, 3)[sub, :2] for i in range(n)])
    return theirs, lms[:, sub, :2]


def fit_through(predict, n: int = FIT_N, source: str = "", log=None) -> DefinitionAdapter:
    """A linear adapter for a landmark predictor, fitted on ``fit_points``."""
    if log:
        log(f"fitting the definition adapter on {n} renders")
    return DefinitionAdapter(source=source).fit(*fit_points(predict, n))
