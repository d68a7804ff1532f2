"""Jitter, lag and accuracy of the video loop on synthetic sequences with the truth of every frame.

Each pipeline (a landmark + blendshape variant pair) runs the live loop
(``harness.video.loop.VideoTracker``: detection, tracking, one landmark pass a frame)
once per sequence; the raw landmark and score streams are recorded and each
filter setting is applied to them exactly as the live loop would
(``harness.video.filters.filter_streams``), so one run measures every filter.

- jitter (still sequences): frame-to-frame RMS displacement of the 146
  blendshape-input landmarks in % of the inter-ocular distance, and RMS
  frame-to-frame change of the 52 scores; the truth's own (the head's sway) is
  given beside it;
- lag (steps and ramps, ``models.face.sequences.EVENTS``): the delay in frames
  that maximizes the cross-correlation of a prediction with the truth over the
  event's window (parabolic sub-frame peak, +-``MAX_LAG``). Landmarks: their
  progress along the truth's own motion in the window; scores: the moving
  coefficient (jawOpen). The model's own response is not linear (a jawOpen ramp reads near 0 before the
  truth does), which biases the lag against the truth; the filter's ``added_lag`` is the same
  cross-correlation of the filtered output against the raw one;
- accuracy (moving sequences): MNE of the 146 landmarks (%), MAE of the 52
  scores, and the mean blink peak (eyeBlink L/R) of the blink sequences.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.face.sequences import EVENTS, MOVING, Sequence, make_sequence

MAX_LAG = 6
CACHE = Path(__file__).resolve().parents[2] / ".cache" / "video"
RENDER_VERSION = 1
TEST_SET = (("still", 0), ("still", 1), ("still", 2), ("smooth", 0), ("smooth", 1), ("blink", 0), ("blink", 1),
            ("mouth_step", 0), ("mouth_step", 1), ("turn_step", 0), ("turn_step", 1))
# --quick (a smoke run, ~2 min in all): jitter at rest, a blink, a mouth step and a head turn; no slow drift
QUICK_SET = (("still", 0), ("blink", 0), ("mouth_step", 0), ("turn_step", 0))


@dataclass
class Streams:
    """One pipeline's raw output on one sequence (NaN where no face was tracked)."""
    seq: Sequence
    landmarks: np.ndarray     # (T, 478, 3)
    scores: np.ndarray        # (T, 52)
    track: np.ndarray         # (T,) track id, -1 without a face
    ms: list

    @property
    def face(self) -> np.ndarray:
        return self.track >= 0


def sequence_frames(seq: Sequence, cache: Path | None = CACHE, key: str | None = None) -> np.ndarray:
    """The rendered frames of ``seq``, cached under .cache/video as ``key`` (default: its name; renders take
    ~0.1 s a frame)."""
    from models.landmarks.video import render_sequence
    if cache is None:
        return render_sequence(seq)
    path = Path(cache) / f"{key or seq.name}-r{RENDER_VERSION}.npy"
    if path.is_file():
        return np.load(path)
    frames = render_sequence(seq)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, frames)
    tmp.replace(path)
    return frames


def run_streams(make_tracker, seq: Sequence, frames: np.ndarray) -> Streams:
    """Record the raw streams of a fresh tracker (``make_tracker(fps)``) over ``frames``."""
    tracker = make_tracker(seq.fps)
    t = len(frames)
    lm, sc, track = np.full((t, 478, 3), np.nan), np.full((t, 52), np.nan), np.full(t, -1)
    ms = []
    for i, f in enumerate(frames):
        r = tracker(f)
        ms.append(r.ms)
        if r.face:
            lm[i], sc[i], track[i] = r.raw_landmarks, r.raw_scores, r.track
    return Streams(seq, lm, sc, track, ms)


def iods(lm: np.ndarray) -> np.ndarray:
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER
    return np.linalg.norm(lm[:, LEFT_EYE_OUTER, :2] - lm[:, RIGHT_EYE_OUTER, :2], axis=-1)


def filtered(s: Streams, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(landmarks (T, 478, 3), scores (T, 52)) of ``s`` through the filter ``cfg`` (NaN kept where no face)."""
    from harness.video.filters import filter_streams
    ok = s.face
    lm, sc = np.full_like(s.landmarks, np.nan), np.full_like(s.scores, np.nan)
    if ok.any():
        fl, fc = filter_streams(cfg, s.landmarks[ok], s.scores[ok], iods(s.landmarks[ok]), s.seq.fps, s.track[ok])
        lm[ok], sc[ok] = fl, fc
    return lm, sc


def _diff_rms(x: np.ndarray, ok: np.ndarray) -> float:
    """RMS of frame-to-frame changes over consecutive frames both with a face; x (T, ...) -> per-element RMS."""
    both = ok[1:] & ok[:-1]
    if not both.any():
        return float("nan")
    d = (x[1:] - x[:-1])[both]
    return float(np.sqrt(np.mean(d ** 2)))


def landmark_jitter(lm146: np.ndarray, iod: np.ndarray, ok: np.ndarray) -> float:
    """% IOD: RMS over frames and points of the 2D frame-to-frame displacement."""
    both = ok[1:] & ok[:-1]
    if not both.any():
        return float("nan")
    d = np.linalg.norm(lm146[1:, :, :2] - lm146[:-1, :, :2], axis=-1)[both]
    return float(np.sqrt(np.mean(d ** 2)) / np.mean(iod[ok]) * 100)


def lag_frames(pred: np.ndarray, truth: np.ndarray, max_lag: int = MAX_LAG) -> float:
    """Delay (frames, > 0 = the prediction is late) maximizing the Pearson correlation of ``pred`` with ``truth``
    (1D, one window, the event away from its ends), with a parabolic sub-frame peak."""
    n = len(truth)
    core = slice(max_lag, n - max_lag)
    p = pred[core]
    cs = []
    for k in range(-max_lag, max_lag + 1):
        t = truth[max_lag - k: n - max_lag - k]
        ok = np.isfinite(p) & np.isfinite(t)
        if ok.sum() < 3 or np.std(p[ok]) == 0 or np.std(t[ok]) == 0:
            cs.append(-np.inf)
            continue
        cs.append(float(np.corrcoef(p[ok], t[ok])[0, 1]))
    cs = np.array(cs)
    j = int(np.argmax(cs))
    if not np.isfinite(cs[j]):
        return float("nan")
    off = 0.0
    if 0 < j < len(cs) - 1 and np.isfinite(cs[j - 1]) and np.isfinite(cs[j + 1]):
        den = cs[j - 1] - 2 * cs[j] + cs[j + 1]
        off = 0.5 * (cs[j - 1] - cs[j + 1]) / den if den < 0 else 0.0
    return float(j - max_lag + off)


def progress(lm146: np.ndarray, truth146: np.ndarray, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks' progress (0 -> 1) along the truth's motion from frame a to frame b - 1: (pred, truth)."""
    ref, d = truth146[a], truth146[b - 1] - truth146[a]
    norm = float((d ** 2).sum())
    f = lambda x: ((x[a:b] - ref) * d).sum((1, 2)) / norm  # noqa: E731
    return f(lm146), f(truth146)


def sequence_metrics(s: Streams, lm: np.ndarray, sc: np.ndarray) -> dict:
    """Per-sequence metrics of one (filtered or raw) output."""
    import torch

    from models.face.mne import per_sample
    from models.face.topology import blendshape_names, subset146
    seq, ok = s.seq, s.face
    sub = subset146()
    lm146, truth146 = lm[:, sub, :2], seq.landmarks146
    out = {"kind": seq.kind, "seq": seq.name, "frames": len(seq), "tracked": float(ok.mean())}
    if seq.kind == "still":
        out["jitter_lm"] = landmark_jitter(lm146, iods(seq.landmarks478), ok)
        out["jitter_lm_truth"] = landmark_jitter(truth146, iods(seq.landmarks478), np.ones(len(seq), bool))
        out["jitter_coef"] = _diff_rms(sc, ok)
        out["jitter_coef_truth"] = _diff_rms(seq.geometry_coeffs, np.ones(len(seq), bool))
    if seq.kind in MOVING and ok.any():
        out["mne"] = float(per_sample(torch.from_numpy(lm146[ok]).float(),
                                      torch.from_numpy(truth146[ok]).float())["avg"].mean())
        out["coef_mae"] = float(np.abs(sc[ok] - seq.geometry_coeffs[ok]).mean())
    names = blendshape_names()
    if seq.kind == "blink":
        eyes = [names.index("eyeBlinkLeft"), names.index("eyeBlinkRight")]
        on = seq.coeffs[:, eyes[0]] > 0
        starts = np.flatnonzero(on & ~np.r_[False, on[:-1]])
        peaks = [np.nanmax(sc[a:a + 6, eyes]) for a in starts]
        out["blink_peak"] = float(np.nanmean(peaks)) if peaks else float("nan")
    lags: dict[str, list] = {"lag_lm": [], "lag_coef": [], "added_lag_lm": [], "added_lag_coef": []}
    raw146 = s.landmarks[:, sub, :2]
    for _, a, b, coef in EVENTS.get(seq.kind, ()):
        p, t = progress(lm146, truth146, a, b)
        lags["lag_lm"].append(lag_frames(p, t))
        lags["added_lag_lm"].append(lag_frames(p, progress(raw146, truth146, a, b)[0]))
        if coef:
            j = names.index(coef)
            lags["lag_coef"].append(lag_frames(sc[a:b, j], seq.geometry_coeffs[a:b, j]))
            lags["added_lag_coef"].append(lag_frames(sc[a:b, j], s.scores[a:b, j]))
    out.update({k: v for k, v in lags.items() if v})
    return out


def sequence_means(per_seq: list[dict]) -> dict:
    """Means over sequences of each metric (lags: mean and worst over all events)."""
    def mean(k):
        v = [m[k] for m in per_seq if k in m and np.isfinite(m[k])]
        return float(np.mean(v)) if v else None
    out = {k: mean(k) for k in ("jitter_lm", "jitter_lm_truth", "jitter_coef", "jitter_coef_truth", "mne",
                                "coef_mae", "blink_peak", "tracked")}
    for k in ("lag_lm", "lag_coef", "added_lag_lm", "added_lag_coef"):
        v = [x for m in per_seq for x in m.get(k, []) if np.isfinite(x)]
        out[k] = float(np.mean(v)) if v else None
        out[k + "_max"] = float(np.max(v)) if v else None
    return out


def evaluate_filters(streams: list[Streams], filters: dict) -> dict[str, dict]:
    """{filter name: summary} over the recorded streams for each filter config in ``filters``."""
    out = {}
    for name, cfg in filters.items():
        per = [sequence_metrics(s, *filtered(s, cfg)) for s in streams]
        out[name] = sequence_means(per) | {"per_sequence": per}
    return out
