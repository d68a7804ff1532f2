"""Temporal filters for the video loop, and the per-user neutral calibration.

One-Euro filter (Casiez, Roussel, Vogel, CHI 2012), per element: a first-order
low-pass whose cutoff rises with the signal's speed,
``fc = min_cutoff + beta * |dx/dt|`` (Hz), the speed itself low-passed at
``d_cutoff``; ``alpha = 1 / (1 + fps / (2 pi fc))``. A still signal gets the low
``min_cutoff`` (jitter removed), a fast one a high cutoff (little lag).
Landmarks are filtered in units of the face's size: their speed is divided by
the frame's inter-ocular distance (px), so ``beta`` is per IOD/s and the same
parameters hold for a small and a large face. Coefficients are filtered as they
are (speed in units/s). The defaults (``DEFAULTS``) are the ones chosen on the
validation sequences by ``blendbench video-bench --sweep`` (README, "Video").

Neutral calibration: the rest scores ``r`` (median of the first frames, or of a
neutral picture) map to 0 and 1 stays 1, ``s' = clip((s - r) / (1 - r), 0, 1)``:
a user whose resting eyes read eyeBlink 0.2 still reaches 1 when the eye
closes (subtracting ``r`` would cap the blink at 0.8).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from models.errors import BadInput

FILTERS = ("none", "one-euro")


@dataclass(frozen=True)
class OneEuroParams:
    min_cutoff: float      # Hz at rest
    beta: float            # Hz per unit of speed (IOD/s for landmarks, 1/s for coefficients)
    d_cutoff: float = 1.0  # Hz, the speed's own low-pass


@dataclass(frozen=True)
class FilterConfig:
    kind: str = "one-euro"
    landmarks: OneEuroParams = field(default_factory=lambda: OneEuroParams(0.1, 20.0))
    coeffs: OneEuroParams = field(default_factory=lambda: OneEuroParams(1.0, 10.0))

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        if self.kind == "none":
            return "no filter"
        lm, co = self.landmarks, self.coeffs
        return (f"one-euro landmarks (min_cutoff {lm.min_cutoff:g} Hz, beta {lm.beta:g}/IOD, d_cutoff "
                f"{lm.d_cutoff:g} Hz), coefficients (min_cutoff {co.min_cutoff:g} Hz, beta {co.beta:g}, "
                f"d_cutoff {co.d_cutoff:g} Hz)")


DEFAULTS = FilterConfig()


def filter_config(kind: str, landmarks: OneEuroParams | None = None, coeffs: OneEuroParams | None = None
                  ) -> FilterConfig:
    if kind not in FILTERS:
        raise BadInput(f"--filter {kind!r}: unknown; known: {', '.join(FILTERS)}")
    return FilterConfig(kind, landmarks or DEFAULTS.landmarks, coeffs or DEFAULTS.coeffs)


def _alpha(cutoff, fps: float):
    return 1.0 / (1.0 + fps / (2 * math.pi * cutoff))


class OneEuro:
    """Streaming One-Euro filter over arrays of a fixed shape; ``reset()`` forgets the past."""

    def __init__(self, params: OneEuroParams, fps: float):
        if not (fps > 0 and math.isfinite(fps)):
            raise BadInput(f"frame rate {fps!r}: must be a positive number")
        if not (params.min_cutoff > 0 and params.beta >= 0 and params.d_cutoff > 0):
            raise BadInput(f"one-euro parameters {params}: need min_cutoff > 0, beta >= 0, d_cutoff > 0")
        self.p, self.fps = params, float(fps)
        self.a_d = _alpha(params.d_cutoff, self.fps)
        self.reset()

    def reset(self) -> None:
        self.x = self.dx = None

    def __call__(self, x: np.ndarray, scale: float = 1.0) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if self.x is None:
            self.x, self.dx = x.copy(), np.zeros_like(x)
            return x.copy()
        dx = (x - self.x) * self.fps / scale
        self.dx += self.a_d * (dx - self.dx)
        a = _alpha(self.p.min_cutoff + self.p.beta * np.abs(self.dx), self.fps)
        self.x = self.x + a * (x - self.x)
        return self.x.copy()


class PassThrough:
    def reset(self) -> None:
        pass

    def __call__(self, x: np.ndarray, scale: float = 1.0) -> np.ndarray:
        return np.asarray(x, np.float64).copy()


def make_filters(cfg: FilterConfig, fps: float):
    """(landmark filter, coefficient filter) for one face track."""
    if cfg.kind == "none":
        return PassThrough(), PassThrough()
    return OneEuro(cfg.landmarks, fps), OneEuro(cfg.coeffs, fps)


def filter_streams(cfg: FilterConfig, landmarks: np.ndarray, coeffs: np.ndarray, iod: np.ndarray, fps: float,
                   track: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The filtered (T, K, D) landmarks and (T, C) coefficients of recorded raw streams, exactly as the video
    loop filters them live; ``track`` (T,) ids restart the filters where the face was re-detected."""
    fl, fc = make_filters(cfg, fps)
    out_l, out_c = np.empty_like(landmarks, np.float64), np.empty_like(coeffs, np.float64)
    for i in range(len(landmarks)):
        if track is not None and i and track[i] != track[i - 1]:
            fl.reset()
            fc.reset()
        out_l[i] = fl(landmarks[i], float(iod[i]))
        out_c[i] = fc(coeffs[i])
    return out_l, out_c


# the full pipeline's eyeBlink reading on a closed eye, measured on the validation blink sequences (torch
# fp32) by `blendbench video-bench --eye-ceiling` (docs/results/video/eye_ceiling.json). What it costs (false
# blinks, rest jitter) is scored on held-out sequences by the blink table (harness.video.blinks).
# Our landmark model closes rendered eyelids only part way (eyeBlink peaks ~0.3-0.5 through the pipeline,
# 0.89 on the true landmarks): a calibration that kept 1 as the top would leave every blink at a third.
# The readings differ per identity (0.23-0.54 over the 9 validation blinks), so the calibration raises a
# coefficient's top to EYE_ADAPT x the highest reading it has seen of this user: one full blink sets it.
EYE_CEILING = {"eyeBlinkLeft": 0.32, "eyeBlinkRight": 0.27}
EYE_ADAPT = 0.9
# k of NeutralCalibration's dead zone (rest + k x the user's rest noise maps to 0). 0: none, the calibration as it
# was. Chosen by ``blendbench video-bench --blink-val`` on the calibration sequences only (harness.video.blinks
# CHOICE, val split), by a rule written before any held-out figure was seen (blinks.DEAD_ZONE_RULE).
REST_DEAD_ZONE = 0.0
CALIB_FRAMES = 30       # the calibration frames of the measurements (the neutral-calibration figures, the blink table)


def eye_ceiling() -> dict[int, float]:
    """:data:`EYE_CEILING` by coefficient index (MediaPipe's order)."""
    from models.face.topology import blendshape_names
    names = blendshape_names()
    return {names.index(k): v for k, v in EYE_CEILING.items()}


class NeutralCalibration:
    """Rest scores of one user -> 0, 1 stays 1. Feed ``observe`` the scores of neutral frames until ``ready``
    (``n`` of them; the rest is their median), or give ``rest`` directly (from a neutral picture). Indices in
    ``untouched`` pass through (``_neutral``, output 0, is high at rest by design). ``ceiling`` {index: value}:
    for those coefficients (the eye blinks, :func:`eye_ceiling`) the pipeline's closed-eye reading is mapped
    to 1 instead of 1 itself: (s - rest) / (top - rest), top = max(ceiling, EYE_ADAPT x the user's highest
    reading so far). ``dead_zone`` k: the user's own rest noise maps to 0 too, ``rest`` above becomes
    ``rest + k x noise`` (noise: 1.4826 x the median absolute deviation of the calibration frames, per
    coefficient; none from a neutral picture), so the gain 1 / (top - rest) does not multiply the rest jitter."""

    def __init__(self, n: int = 30, rest: np.ndarray | None = None, untouched: tuple[int, ...] = (0,),
                 ceiling: dict[int, float] | None = None, dead_zone: float | None = None):
        if rest is None and n < 1:
            raise BadInput(f"--calibrate-neutral {n}: need at least one frame")
        self.n, self.untouched = n, list(untouched)
        self.ceiling = dict(ceiling or {})
        self.dead_zone = REST_DEAD_ZONE if dead_zone is None else float(dead_zone)
        self.highest: dict[int, float] = {}
        self.seen: list[np.ndarray] = []
        self.rest = None if rest is None else np.clip(np.asarray(rest, np.float64), 0.0, 0.95)
        self.noise = None if rest is None else np.zeros_like(self.rest)

    @property
    def ready(self) -> bool:
        return self.rest is not None

    def observe(self, scores: np.ndarray) -> None:
        if self.ready:
            return
        self.seen.append(np.asarray(scores, np.float64))
        if len(self.seen) >= self.n:
            seen = np.stack(self.seen)
            self.rest = np.clip(np.median(seen, 0), 0.0, 0.95)
            self.noise = 1.4826 * np.median(np.abs(seen - np.median(seen, 0)), 0)

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        s = np.asarray(scores, np.float64)
        if not self.ready:
            return s
        top = np.ones_like(self.rest)
        for i, c in self.ceiling.items():
            if i < len(top):
                if np.isfinite(s[i]):
                    self.highest[i] = max(self.highest.get(i, 0.0), float(s[i]))
                top[i] = min(1.0, max(float(c), EYE_ADAPT * self.highest.get(i, 0.0), float(self.rest[i]) + 0.05))
        lo = np.minimum(self.rest + self.dead_zone * self.noise, (self.rest + top) / 2)
        out = np.clip((s - lo) / (top - lo), 0.0, 1.0)
        out[self.untouched] = s[self.untouched]
        return out


def calibrate_streams(coeffs: np.ndarray, n: int, untouched: tuple[int, ...] = (0,),
                      ceiling: dict[int, float] | None = None, dead_zone: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(T, C) scores calibrated on their own first ``n`` frames, as the live loop does; returns (out, rest)."""
    cal = NeutralCalibration(n, untouched=untouched, ceiling=ceiling, dead_zone=dead_zone)
    out = np.empty_like(coeffs, np.float64)
    for i, s in enumerate(coeffs):
        cal.observe(s)
        out[i] = cal(s)
    return out, cal.rest
