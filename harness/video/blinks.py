"""The blink table: the neutral calibration's blinks scored on held-out synthetic sequences.

The calibration's top for an eye is ``max(ceiling, EYE_ADAPT x highest reading)``, so any reading at or above
the ceiling maps to 1: a calibrated blink peak of 1 holds by construction and says nothing alone. What it costs
is measured beside it, on sequences no calibration constant was chosen on:

- sequences (``expression_sequence``, 150 frames at 30 FPS, an identity with a rest offset as the ``calib``
  sequences have): rest for the 30 calibration frames and 15 more, a blink, a smile (mouthSmile 0.8 with
  cheekSquint 0.4, a real smile raises the cheeks), a jaw opening (0.7), a head turn (yaw 30 deg, left or right
  by seed) held 0.6 s with a blink while turned, rest (``LAYOUT``);
- seeds: held out ``HELD_OUT`` (test split 100-102; ``--quick``: 100), apart from the eye ceiling's (blink
  sequences, val split 0-2) and the calibration figures' (calib, test 0-3). ``CHOICE`` (val split 0-2, the eye
  ceiling's identities) is where a calibration constant may be chosen (``video-bench --blink-val``: the
  dead zone ``REST_DEAD_ZONE`` by ``DEAD_ZONE_RULE``);
- both arms go through the default filter, as the live loop runs it; "uncalibrated" is the filtered output,
  "calibrated" that through ``NeutralCalibration`` with ``eye_ceiling()`` (calibrated on the first 30 tracked
  frames). Only frames after those 30 (tracked) count.

Figures (``score_blinks`` per sequence, ``summarize_blinks`` pooled):

- blink peak: for each eye and each blink (a run of frames whose TRUE eyeBlink >= ``BLINK_ON`` 0.8), the
  highest output on those frames; the figure is the median over every (sequence, blink, eye);
- false-blink rate: of the frames where both eyes' TRUE eyeBlink < ``BLINK_OFF`` 0.2, the share where either
  eye's calibrated eyeBlink > ``FALSE_AT`` 0.5 (pooled over sequences; per segment in ``false_by_segment``);
- rest jitter: RMS frame-to-frame change of eyeBlink L/R over consecutive frames of the rest windows
  (``REST_WINDOWS``), uncalibrated and calibrated, and their ratio (the calibration divides by ``top - rest``,
  which multiplies the eyes' jitter).

Goals (``GOALS``): calibrated blink >= 0.8, false blinks <= 2 % of frames, rest jitter <= 2 x uncalibrated.
"""
from __future__ import annotations

import hashlib

import numpy as np

from harness.video.filters import CALIB_FRAMES

BLINK_ON, BLINK_OFF, FALSE_AT = 0.8, 0.2, 0.5
GOALS = {"blink_cal": 0.8, "false_blink_rate": 0.02, "rest_jitter_ratio": 2.0}
EYES = ("eyeBlinkLeft", "eyeBlinkRight")
HELD_OUT = {"split": "test", "seeds": (100, 101, 102), "quick_seeds": (100,)}
CHOICE = {"split": "val", "seeds": (0, 1, 2)}
APART = "the eye ceiling was measured on val blink seeds 0-2, the calibration figures use calib test seeds 0-3"
FRAMES = 150
# (segment, first frame, end frame); frames not listed are rest
LAYOUT = (("blink", 45, 50), ("smile", 55, 75), ("jaw", 80, 100), ("turn", 105, 135), ("blink", 117, 122))
REST_WINDOWS = ((30, 45), (139, 150))     # rest away from the events (the filter settles after the turn)
TAIL = 3            # rest frames just after a blink are labelled "after blink" in the per-segment counts


def segment_labels(t: int = FRAMES) -> np.ndarray:
    """(T,) the segment of each frame: rest, blink, after blink, smile, jaw, turn (a blink while turned: blink)."""
    lab = np.array(["rest"] * t, dtype=object)
    for name, a, b in LAYOUT:
        lab[a:b] = name
    for name, a, b in LAYOUT:
        if name == "blink":
            tail = slice(b, min(t, b + TAIL))
            lab[tail] = np.where(lab[tail] == "rest", "after blink", lab[tail])
    return lab


def _expression_trajectory(seed: int, rng, engine, g):
    """(coeffs, euler, shift) of the expression sequence: a still face (the generator's ``still`` kind, its
    near-neutral face and sway) with the ``LAYOUT`` events on it."""
    from models.face.sequences import _blink_profile, _ease, _trajectory
    from models.face.topology import blendshape_names
    idx = {n: i for i, n in enumerate(blendshape_names())}
    coeffs, euler, shift = _trajectory("still", FRAMES, rng, engine, g)
    bump = lambda n, peak: peak * np.sin(np.linspace(0, np.pi, n)) ** 2  # noqa: E731
    for name, a, b in LAYOUT:
        if name == "blink":
            for e in EYES:
                coeffs[a:b, idx[e]] = _blink_profile()
        elif name == "smile":
            for side in ("Left", "Right"):
                coeffs[a:b, idx["mouthSmile" + side]] = bump(b - a, 0.8)
                coeffs[a:b, idx["cheekSquint" + side]] = bump(b - a, 0.4)
        elif name == "jaw":
            coeffs[a:b, idx["jawOpen"]] = bump(b - a, 0.7)
        elif name == "turn":
            yaw = np.radians(30.0) * (1 if seed % 2 == 0 else -1)
            ramp = _ease(np.zeros(1), np.ones(1), 6)[:, 0]
            path = np.concatenate([ramp, np.ones(b - a - 12), 1 - ramp])
            euler[a:b, 0] += yaw * path
    return np.clip(coeffs, 0, 1).astype(np.float32), euler, shift


def expression_sequence(seed: int, split: str = "test"):
    """The seeded expression sequence (``models.face.sequences.Sequence``, kind "expressions") of the identity
    ``make_sequence`` gives this split and seed, with a rest offset; projected as ``make_sequence`` projects."""
    import torch

    from models.face.data_engine import IOD_CM, euler_to_matrix
    from models.face.sequences import SPLIT_BASE, VIDEO_SEED_OFFSET, Sequence, sample_rest_offset, video_engine
    from models.face.topology import blendshape_names
    if split not in SPLIT_BASE:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLIT_BASE)}")
    engine = video_engine()
    s = VIDEO_SEED_OFFSET + SPLIT_BASE[split] + seed
    g, rng = torch.Generator().manual_seed(s), np.random.default_rng(s)
    identity = torch.randn(1, 100, generator=g)
    coeffs, euler, shift = _expression_trajectory(seed, rng, engine, g)
    offset = sample_rest_offset(rng)
    geom = coeffs.copy()
    idx = {n: i for i, n in enumerate(blendshape_names())}
    for n, r in offset.items():
        geom[:, idx[n]] = r + (1 - r) * coeffs[:, idx[n]]
    cam, t = engine.cfg.camera, FRAMES
    rot = euler_to_matrix(*(torch.from_numpy(euler[:, k]).float() for k in range(3)))
    dist = cam.focal * IOD_CM / rng.uniform(60, 80)
    neutral = engine.face.landmarks(identity, torch.zeros(1, 52), None)
    c = (neutral @ rot.transpose(1, 2)).mean(1)
    sh = torch.from_numpy(shift).float()
    trans = torch.stack([sh[:, 0] * dist / cam.focal - c[:, 0], -sh[:, 1] * dist / cam.focal - c[:, 1],
                         -dist - c[:, 2]], 1)
    px = engine.project(engine.face.landmarks(identity.expand(t, -1), torch.from_numpy(geom), None), rot, trans)
    depth = px[..., 2:]
    z = (depth - depth.mean(1, keepdim=True)) * cam.focal / depth.mean(1, keepdim=True)
    lm478 = torch.cat([px[..., :2], z], -1).numpy().astype(np.float32)
    xy = lm478[..., :2]
    inside = ((xy >= 0) & (xy < cam.size)).all(-1).mean(-1).astype(np.float32)
    return Sequence("expressions", seed, split, coeffs, geom.astype(np.float32), rot.numpy().astype(np.float32),
                    trans.numpy().astype(np.float32), identity[0].numpy(), lm478,
                    np.ascontiguousarray(lm478[:, list(engine.sub), :2]), inside, offset, cam)


def render_key(seq) -> str:
    """The render cache's name of an expression sequence: its name and a digest of its geometry (a change of
    ``LAYOUT`` renders anew)."""
    return f"{seq.name}-{hashlib.sha1(seq.landmarks478.tobytes()).hexdigest()[:10]}"


# ---- figures (arrays in, numbers out) --------------------------------------------------------------------
def blink_peaks(truth: np.ndarray, out: np.ndarray, valid: np.ndarray) -> list[float]:
    """truth, out (T, 2) eyeBlink L/R; per eye and per blink (a run of valid frames whose truth >= BLINK_ON),
    the highest ``out`` on that run."""
    peaks = []
    for e in range(truth.shape[1]):
        on = valid & (truth[:, e] >= BLINK_ON)
        starts = np.flatnonzero(on & ~np.r_[False, on[:-1]])
        ends = np.flatnonzero(on & ~np.r_[on[1:], False]) + 1
        peaks += [float(np.nanmax(out[a:b, e])) for a, b in zip(starts, ends) if np.isfinite(out[a:b, e]).any()]
    return peaks


def false_blink_frames(truth: np.ndarray, out: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(counted, false) (T,) masks: counted = valid frames where both eyes' truth < BLINK_OFF; false = counted
    frames where either eye's ``out`` > FALSE_AT."""
    counted = valid & (truth < BLINK_OFF).all(1)
    return counted, counted & (np.nan_to_num(out, nan=0.0) > FALSE_AT).any(1)


def rest_jitter_sums(x: np.ndarray, rest: np.ndarray) -> tuple[float, int]:
    """(sum of squared frame-to-frame changes, their count) of x (T, K) over consecutive frames both in
    ``rest``: pooled over sequences, sqrt(sum / count) is the RMS."""
    both = rest[1:] & rest[:-1]
    d = (x[1:] - x[:-1])[both]
    d = d[np.isfinite(d).all(1)]
    return float((d ** 2).sum()), int(d.size)


def calibrator(dead_zone: float | None = None):
    """The calibration under test: ``NeutralCalibration`` with the eye ceiling on the first CALIB_FRAMES
    ((N, 52) tracked output -> calibrated); ``dead_zone`` None: the shipped ``REST_DEAD_ZONE``."""
    from harness.video.filters import calibrate_streams, eye_ceiling
    return lambda unc: calibrate_streams(unc, CALIB_FRAMES, ceiling=eye_ceiling(), dead_zone=dead_zone)[0]


def score_blinks(truth: np.ndarray, unc: np.ndarray, ok: np.ndarray, labels: np.ndarray, eyes: list[int],
                 calibrate=None, rest_windows=REST_WINDOWS) -> dict:
    """One sequence: truth (T, 52) relative to the user's rest, unc (T, 52) the uncalibrated (filtered) output,
    ok (T,) tracked frames, labels (T,) segments. ``calibrate`` maps the tracked (N, 52) output to calibrated
    scores, as the live loop calibrates (only frames with a face reach it)."""
    calibrate = calibrate or calibrator()
    cal = np.full_like(unc, np.nan, dtype=np.float64)
    if ok.any():
        cal[ok] = calibrate(unc[ok])
    valid = ok & (np.cumsum(ok) > CALIB_FRAMES)
    rest = np.zeros(len(ok), bool)
    for a, b in rest_windows:
        rest[a:b] = True
    rest &= valid
    t2, u2, c2 = truth[:, eyes], unc[:, eyes], cal[:, eyes]
    counted, false = false_blink_frames(t2, c2, valid)
    _, false_unc = false_blink_frames(t2, u2, valid)
    by_seg = {str(s): [int(false[labels == s].sum()), int(counted[labels == s].sum())]
              for s in dict.fromkeys(labels.tolist())}
    return {"peaks_uncal": blink_peaks(t2, u2, valid), "peaks_cal": blink_peaks(t2, c2, valid),
            "counted": int(counted.sum()), "false": int(false.sum()), "false_uncal": int(false_unc.sum()),
            "false_by_segment": by_seg, "jitter_uncal": rest_jitter_sums(u2, rest),
            "jitter_cal": rest_jitter_sums(c2, rest), "tracked": float(ok.mean())}


def summarize_blinks(per_seq: list[dict]) -> dict:
    """The pooled figures over sequences (definitions: the module's docstring) and each goal's pass/fail."""
    med = lambda k: float(np.median(v)) if (v := [p for s in per_seq for p in s[k]]) else None  # noqa: E731
    counted = sum(s["counted"] for s in per_seq)
    rate = lambda k: sum(s[k] for s in per_seq) / counted if counted else None  # noqa: E731
    jit = {}
    for k in ("jitter_uncal", "jitter_cal"):
        ss, n = sum(s[k][0] for s in per_seq), sum(s[k][1] for s in per_seq)
        jit[k] = float(np.sqrt(ss / n)) if n else None
    ratio = jit["jitter_cal"] / jit["jitter_uncal"] if jit["jitter_uncal"] and jit["jitter_cal"] is not None else None
    segs: dict[str, list[int]] = {}
    for s in per_seq:
        for k, (f, n) in s["false_by_segment"].items():
            segs[k] = [segs.get(k, [0, 0])[0] + f, segs.get(k, [0, 0])[1] + n]
    out = {"blink_uncal": med("peaks_uncal"), "blink_cal": med("peaks_cal"), "false_blink_rate": rate("false"),
           "false_blink_rate_uncal": rate("false_uncal"), "false_blinks": sum(s["false"] for s in per_seq),
           "false_blinks_uncal": sum(s["false_uncal"] for s in per_seq),
           "counted_frames": counted, "false_by_segment": segs, "rest_jitter_uncal": jit["jitter_uncal"],
           "rest_jitter_cal": jit["jitter_cal"], "rest_jitter_ratio": ratio,
           "blinks": sum(len(s["peaks_cal"]) for s in per_seq)}
    return out | {"goals": dict(GOALS), "passed": judge_blinks(out)}


def judge_blinks(fig: dict) -> dict[str, bool | None]:
    """Each goal: True / False, None when its figure is missing."""
    v = lambda k: fig.get(k)  # noqa: E731
    return {"blink_cal": None if v("blink_cal") is None else v("blink_cal") >= GOALS["blink_cal"],
            "false_blink_rate": None if v("false_blink_rate") is None
            else v("false_blink_rate") <= GOALS["false_blink_rate"],
            "rest_jitter_ratio": None if v("rest_jitter_ratio") is None
            else v("rest_jitter_ratio") <= GOALS["rest_jitter_ratio"]}


# ---- the measurement ---------------------------------------------------------------------------------------
def record_expressions(make_tracker, split: str, seeds, progress=None) -> list[dict]:
    """[{"seq", "truth", "unc", "ok"}]: the tracker's (``make_tracker(fps)``, unfiltered) output on each expression
    sequence through the default filter (the uncalibrated arm)."""
    from harness.video.filters import DEFAULTS
    from harness.video.temporal import filtered, run_streams, sequence_frames
    out = []
    for seed in seeds:
        seq = expression_sequence(seed, split)
        s = run_streams(make_tracker, seq, sequence_frames(seq, key=render_key(seq)))
        out.append({"seq": seq.name, "truth": seq.coeffs, "unc": filtered(s, DEFAULTS)[1], "ok": s.face})
        if progress:
            progress(f"blinks {seq.name}")
    return out


def score_recorded(recorded: list[dict], calibrate=None) -> dict:
    """``summarize_blinks`` of recorded sequences under one calibration."""
    from models.face.topology import blendshape_names
    names = blendshape_names()
    eyes, labels = [names.index(e) for e in EYES], segment_labels()
    per = [{"seq": r["seq"]} | score_blinks(r["truth"], r["unc"], r["ok"], labels, eyes, calibrate)
           for r in recorded]
    return summarize_blinks(per) | {"sequences": [p["seq"] for p in per], "per_sequence": per}


def blink_table(make_tracker, pipeline: str, quick: bool = False, progress=None) -> dict:
    """The blink table's data: a tracker (``make_tracker(fps)``, unfiltered; ``pipeline`` its name) on the
    held-out expression sequences, the default filter, uncalibrated vs the shipped calibration."""
    import time

    from harness.video.filters import REST_DEAD_ZONE
    t0 = time.perf_counter()
    seeds = HELD_OUT["quick_seeds"] if quick else HELD_OUT["seeds"]
    doc = score_recorded(record_expressions(make_tracker, HELD_OUT["split"], seeds, progress))
    return doc | {"pipeline": pipeline, "split": HELD_OUT["split"], "seeds": list(seeds), "held_out": True,
                  "apart_from": APART,
                  "dead_zone": REST_DEAD_ZONE, "frames": FRAMES, "calib_frames": CALIB_FRAMES,
                  "seconds": round(time.perf_counter() - t0, 1)}


# written before any held-out figure was seen; applied by choose_dead_zone on CHOICE only
DEAD_ZONE_CANDIDATES = (0.0, 1.0, 2.0, 3.0, 4.0)
DEAD_ZONE_RULE = ("on the calibration sequences (val split, seeds 0-2), the smallest dead zone k of "
                  "DEAD_ZONE_CANDIDATES whose blink peak, false-blink rate and rest-jitter ratio all meet GOALS; "
                  "none does: k = 0 (the calibration unchanged)")


def choose_dead_zone(make_tracker, pipeline: str, progress=None) -> dict:
    """The blink figures of every dead-zone candidate on the calibration sequences (``CHOICE``), and the one
    ``DEAD_ZONE_RULE`` picks."""
    recorded = record_expressions(make_tracker, CHOICE["split"], CHOICE["seeds"], progress)
    rows = []
    for k in DEAD_ZONE_CANDIDATES:
        doc = score_recorded(recorded, calibrator(k))
        rows.append({"dead_zone": k} | {f: v for f, v in doc.items() if f not in ("per_sequence", "goals")})
    ok = [r["dead_zone"] for r in rows if all(r["passed"].values())]
    return {"rule": DEAD_ZONE_RULE, "candidates": rows, "chosen": min(ok) if ok else 0.0, "pipeline": pipeline,
            "split": CHOICE["split"], "seeds": list(CHOICE["seeds"]), "goals": dict(GOALS)}
