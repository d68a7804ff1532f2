"""The video measurements: jitter / lag / accuracy per pipeline variant x filter, the filter sweep that chose
the defaults, the neutral-calibration figures and the blink table (``blendbench video-bench``; the nightly's
video step).

A pipeline is a landmark + blendshape pair of one variant kind: torch fp32 from the registry, and each
``format.precision`` both models were exported in (ONNX on ONNX Runtime, TFLite on LiteRT). Rows:
``{"pipeline", "filter", "jitter_lm", "jitter_lm_truth", "jitter_coef", "jitter_coef_truth", "lag_lm",
"lag_lm_max", "lag_coef", "lag_coef_max", "added_lag_lm", "added_lag_lm_max", "added_lag_coef",
"added_lag_coef_max", "mne", "coef_mae", "blink_peak", "tracked", "status", "reason"}`` (see
``harness.video.temporal`` for the definitions).
"""
from __future__ import annotations

import itertools
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from harness.video.filters import CALIB_FRAMES, DEFAULTS, FilterConfig, OneEuroParams
from harness.video.temporal import QUICK_SET, TEST_SET, evaluate_filters, run_streams, sequence_frames
from models.face.sequences import make_sequence

VAL_SET = (("still", 0), ("still", 1), ("smooth", 0), ("blink", 0), ("mouth_step", 0), ("turn_step", 0))
CALIB_IDS = 4
VIDEO_WORKERS = max(1, min(2, os.cpu_count() or 1))    # pipelines recorded at once (measure_video)
SWEEP_MIN_CUTOFF = (0.1, 0.25, 0.5, 1.0, 2.0)
SWEEP_BETA = (5.0, 10.0, 20.0, 40.0, 80.0)
# the rules that picked the defaults on the validation sequences (README, "Video")
LANDMARK_RULE = {"added_lag_lm_max": 1.0, "dmne": 0.05}
# blink_keep: a blink is a 5-frame pulse and every low-pass flattens it; 0.9 left the scores' jitter cut at
# 3.1x on the validation set, 0.85 gives 4.5x
COEF_RULE = {"added_lag_coef_max": 1.0, "dmae": 0.002, "blink_keep": 0.85}


def pipelines_for(artifacts: Path | None, variants: list[str] | None = None) -> list[dict]:
    """[{"pipeline", "landmarks", "blendshapes"(, "mirror")}]: torch.fp32, then each kind both models were exported
    in; ``torch.fp32+mirror`` (each landmark pass averaged with its mirror image's) only when ``variants`` asks."""
    torch_fp32 = {"pipeline": "torch.fp32", "landmarks": "landmarks", "blendshapes": "blendshapes"}
    out = [torch_fp32]
    if variants and "torch.fp32+mirror" in variants:
        out.append({**torch_fp32, "pipeline": "torch.fp32+mirror", "mirror": True})
    if artifacts is not None:
        from quantization.manifest import load_manifest
        m = load_manifest(Path(artifacts))
        # our exported variants only: an imported release (MediaPipe's files, another I/O) is not "tflite.fp16"
        by = {(v["model"], f"{v['format']}.{v['precision']}"): v for v in m["variants"]
              if v.get("release", "ours") == "ours" and not v.get("adapter")}
        kinds = sorted({k for (model, k) in by if model == "landmarks" and ("blendshapes", k) in by})
        for k in kinds:
            out.append({"pipeline": k, "landmarks": str(Path(artifacts) / by[("landmarks", k)]["path"]),
                        "blendshapes": str(Path(artifacts) / by[("blendshapes", k)]["path"])})
    if variants:
        out = [p for p in out if p["pipeline"] in variants]
    return out


def tracker_factory(pipe: dict, threads: int = 1, detector: str = "auto"):
    from harness.pipeline import Stage
    from harness.video.loop import VideoTracker, default_detector
    lm, bs = Stage(pipe["landmarks"], threads=threads), Stage(pipe["blendshapes"], threads=threads)
    det, margin, _ = default_detector(detector)
    mirror = bool(pipe.get("mirror"))
    return lambda fps: VideoTracker(lm, bs, det, margin, FilterConfig("none"), fps, mirror=mirror)


def record(pipe: dict, seqs: list, frames: dict, threads: int = 1, detector: str = "auto") -> list:
    make = tracker_factory(pipe, threads, detector)
    return [run_streams(make, s, frames[s.name]) for s in seqs]


def _record_one(pipe: dict, spec, detector: str, seqs=None, frames=None) -> tuple[list | None, str]:
    """(streams, "") of one pipeline over the sequences of ``spec``, or (None, the one-line reason)."""
    try:
        if seqs is None:
            seqs, frames = load_set(spec, "test")     # a pool worker: the frames come from the render cache
        return record(pipe, seqs, frames, detector=detector), ""
    except Exception as e:
        return None, f"{type(e).__name__}: {e}".splitlines()[0][:300]


def _record_all(pipes: list[dict], spec, detector: str, seqs, frames):
    """Each pipeline's streams, in order; two pipelines at a time in worker processes when there are
    several (the video rows measure accuracy and jitter, not time; the frame times are not reported)."""
    if len(pipes) < 2 or VIDEO_WORKERS < 2:
        return [_record_one(p, spec, detector, seqs, frames) for p in pipes]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool
    with ProcessPoolExecutor(VIDEO_WORKERS, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_record_one, p, spec, detector) for p in pipes]
        out = []
        for p, f in zip(pipes, futures):
            try:
                out.append(f.result())
            except BrokenProcessPool:   # the pool could not run it (e.g. a script without a __main__ guard)
                out.append(_record_one(p, spec, detector, seqs, frames))
        return out


def load_set(spec, split: str, progress=None) -> tuple[list, dict]:
    seqs = [make_sequence(k, seed, split) for k, seed in spec]
    frames = {}
    for s in seqs:
        frames[s.name] = sequence_frames(s)
        if progress:
            progress(f"frames {s.name}")
    return seqs, frames


def measure_video(pipes: list[dict], quick: bool = False, filters: dict | None = None, progress=None,
            detector: str = "auto") -> dict:
    """Rows per pipeline x filter on the test sequences, and the raw/filtered traces for the plot."""
    filters = filters or {"none": FilterConfig("none"), "one-euro": DEFAULTS}
    spec = QUICK_SET if quick else TEST_SET
    seqs, frames = load_set(spec, "test", progress)
    rows, traces = [], None
    for pipe, (streams, error) in zip(pipes, _record_all(pipes, spec, detector, seqs, frames)):
        if error:   # a variant that will not load or run is a row, not a crash
            rows += [{"pipeline": pipe["pipeline"], "filter": f, "status": "failed", "reason": error}
                     for f in filters]
            continue
        res = evaluate_filters(streams, filters)
        for f, summary in res.items():
            rows.append({"pipeline": pipe["pipeline"], "filter": f, "status": "ok", "reason": ""}
                        | {k: v for k, v in summary.items() if k != "per_sequence"})
        if traces is None:
            traces = trace_doc(streams, filters)
        if progress:
            progress(f"video {pipe['pipeline']}")
    from harness.video.loop import default_detector
    return {"rows": rows, "traces": traces, "filters": {k: v.to_dict() for k, v in filters.items()},
            "sequences": [s.name for s in seqs], "quick": quick, "detector": default_detector(detector)[2]}


def trace_doc(streams: list, filters: dict, coef: str = "jawOpen") -> dict:
    """One coefficient over the first still and the first step sequence: truth, raw and each filter."""
    from harness.video.temporal import filtered
    from models.face.topology import blendshape_names
    j = blendshape_names().index(coef)
    out = {"coefficient": coef, "sequences": {}}
    for kind in ("still", "mouth_step"):
        s = next((x for x in streams if x.seq.kind == kind), None)
        if s is None:
            continue
        doc = {"truth": s.seq.geometry_coeffs[:, j].tolist(), "raw": np.nan_to_num(s.scores[:, j], nan=-1).tolist()}
        for f, cfg in filters.items():
            if cfg.kind != "none":
                doc[f] = np.nan_to_num(filtered(s, cfg)[1][:, j], nan=-1).tolist()
        out["sequences"][s.seq.name] = doc
    return out


def sweep(progress=None) -> dict:
    """The filter grid on the validation sequences (torch fp32), and the defaults the rules pick."""
    seqs, frames = load_set(VAL_SET, "val", progress)
    streams = record(pipelines_for(None)[0], seqs, frames)
    grid = {"none": FilterConfig("none")}
    for mc, b in itertools.product(SWEEP_MIN_CUTOFF, SWEEP_BETA):
        p = OneEuroParams(mc, b)
        grid[f"{mc:g}/{b:g}"] = FilterConfig("one-euro", p, p)
    res = evaluate_filters(streams, grid)
    base = res["none"]
    table = []
    for name, v in res.items():
        table.append({"filter": name, **{k: v[k] for k in v if k != "per_sequence"},
                      "ratio_lm": base["jitter_lm"] / v["jitter_lm"], "ratio_coef": base["jitter_coef"] / v["jitter_coef"],
                      "dmne": v["mne"] - base["mne"], "dmae": v["coef_mae"] - base["coef_mae"]})
    grid_rows = [r for r in table if r["filter"] != "none"]
    lm_ok = [r for r in grid_rows if r["added_lag_lm_max"] <= LANDMARK_RULE["added_lag_lm_max"]
             and r["dmne"] <= LANDMARK_RULE["dmne"]]
    co_ok = [r for r in grid_rows if r["added_lag_coef_max"] <= COEF_RULE["added_lag_coef_max"]
             and r["dmae"] <= COEF_RULE["dmae"] and r["blink_peak"] >= COEF_RULE["blink_keep"] * base["blink_peak"]]
    pick_lm = max(lm_ok, key=lambda r: r["ratio_lm"]) if lm_ok else None
    pick_co = max(co_ok, key=lambda r: r["ratio_coef"]) if co_ok else None
    parse = lambda r: OneEuroParams(*(float(x) for x in r["filter"].split("/")))  # noqa: E731
    chosen = replace(DEFAULTS, landmarks=parse(pick_lm) if pick_lm else DEFAULTS.landmarks,
                     coeffs=parse(pick_co) if pick_co else DEFAULTS.coeffs)
    return {"table": table, "rules": {"landmarks": LANDMARK_RULE, "coefficients": COEF_RULE},
            "chosen": chosen.to_dict(), "chosen_landmarks": pick_lm and pick_lm["filter"],
            "chosen_coefficients": pick_co and pick_co["filter"], "sequences": [s.name for s in seqs]}


def neutral_calibration(pipe: dict | None = None, n_ids: int = CALIB_IDS, progress=None, detector: str = "auto") -> dict:
    """Neutral calibration on held-out identities with a rest offset (``calib`` sequences, test split): the
    full pipeline from the renders, and the blendshape model alone on the true landmarks (the calibration
    itself, without the landmark model's error). Default filter on, calibrated on the first 30 frames."""
    from harness.video.filters import calibrate_streams, eye_ceiling
    from harness.video.temporal import filtered
    pipe = pipe or pipelines_for(None)[0]
    make = tracker_factory(pipe, detector=detector)
    bs = _truth_scores_fn(pipe)
    per = {"full_pipeline": [], "true_landmarks": []}
    for seed in range(n_ids):
        seq = make_sequence("calib", seed, "test", rest_offset=True)
        frames = sequence_frames(seq)
        s = run_streams(make, seq, frames)
        unc = filtered(s, DEFAULTS)[1]
        per["full_pipeline"].append(calib_metrics(seq, unc, calibrate_streams(np.nan_to_num(unc), CALIB_FRAMES,
                                                                               ceiling=eye_ceiling())[0]))
        truth_raw = bs(seq)
        from harness.video.filters import filter_streams
        unc_t = filter_streams(DEFAULTS, seq.landmarks478, truth_raw, np.ones(len(seq)), seq.fps)[1]
        per["true_landmarks"].append(calib_metrics(seq, unc_t, calibrate_streams(unc_t, CALIB_FRAMES)[0]))
        if progress:
            progress(f"calibration {seq.name}")
    out = {"frames": CALIB_FRAMES, "ids": n_ids, "pipeline": pipe["pipeline"]}
    for k, rows in per.items():
        out[k] = {m: float(np.mean([r[m] for r in rows])) for m in rows[0] if m != "seq"} | {"per_id": rows}
    return out


EYE_SET = (("blink", 0), ("blink", 1), ("blink", 2))


def measure_eye_ceiling(pipe: dict | None = None, progress=None, detector: str = "auto") -> dict:
    """The pipeline's eyeBlink reading on a closed eye (validation blink sequences, default filter): per eye
    the median over blinks of the filtered peak, what ``NeutralCalibration`` maps to 1
    (``harness.video.filters.EYE_CEILING``)."""
    from harness.video.temporal import filtered
    from models.face.topology import blendshape_names
    pipe = pipe or pipelines_for(None)[0]
    names = blendshape_names()
    seqs, frames = load_set(EYE_SET, "val", progress)
    peaks: dict[str, list[float]] = {"eyeBlinkLeft": [], "eyeBlinkRight": []}
    for s in record(pipe, seqs, frames, detector=detector):
        sc = filtered(s, DEFAULTS)[1]
        on = s.seq.coeffs[:, names.index("eyeBlinkLeft")] > 0
        for a in np.flatnonzero(on & ~np.r_[False, on[:-1]]):
            for eye in peaks:
                seg = sc[a:a + 6, names.index(eye)]
                if np.isfinite(seg).any():
                    peaks[eye].append(float(np.nanmax(seg)))
    return {"ceiling": {eye: round(float(np.median(v)), 3) for eye, v in peaks.items() if v},
            "peaks": peaks, "pipeline": pipe["pipeline"], "filter": DEFAULTS.to_dict(),
            "sequences": [s.name for s in seqs], "split": "val"}


def _truth_scores_fn(pipe: dict):
    from harness.pipeline import Stage, TrackedCrop, upright_points
    from models.face.topology import subset146
    stage, sub = Stage(pipe["blendshapes"]), subset146()

    def run(seq) -> np.ndarray:
        out = []
        for lm in seq.landmarks478:
            crop = TrackedCrop.from_landmarks(lm)
            coef, _ = stage(upright_points(lm[sub], crop))
            out.append(np.clip(np.asarray(coef, np.float64).reshape(-1), 0, 1))
        return np.stack(out)
    return run


def calib_metrics(seq, unc: np.ndarray, cal: np.ndarray) -> dict:
    from models.face.topology import blendshape_names
    n = blendshape_names()
    rest = np.r_[30:40, 120:150]
    shapes = np.arange(1, len(n))                   # the 51 shapes: "_neutral" is high at rest by design
    ix = lambda *names: [n.index(x) for x in names]  # noqa: E731
    peak = lambda x, a, b, cols: float(np.mean([np.nanmax(x[a:b, c]) for c in cols]))  # noqa: E731
    offs = ix(*seq.rest_offset)
    eyes, smile, jaw = ix("eyeBlinkLeft", "eyeBlinkRight"), ix("mouthSmileLeft", "mouthSmileRight"), ix("jawOpen")
    return {"seq": seq.name,
            "rest_max_uncal": float(np.nanmean(unc[rest][:, shapes], 0).max()),
            "rest_max_cal": float(np.nanmean(cal[rest][:, shapes], 0).max()),
            "rest_offset_uncal": float(np.nanmean(unc[rest][:, offs])), "rest_offset_cal": float(np.nanmean(cal[rest][:, offs])),
            "blink_uncal": peak(unc, 40, 48, eyes), "blink_cal": peak(cal, 40, 48, eyes),
            "smile_uncal": peak(unc, 60, 86, smile), "smile_cal": peak(cal, 60, 86, smile),
            "jaw_uncal": peak(unc, 95, 121, jaw), "jaw_cal": peak(cal, 95, 121, jaw)}


def video_pre_post(image: dict) -> dict:
    """The video pipeline's app-side work per frame: the full pipeline's (tracked crop, warp, 146 subset, names,
    rotation) plus the default filter on 478 landmarks and 52 scores."""
    from harness.video.loop import measure_filter_ms
    f = measure_filter_ms()
    return {**image, "p90_ms": image["p90_ms"] + f["p90_ms"], "p50_ms": image["p50_ms"] + f["p50_ms"],
            "filter_p90_ms": f["p90_ms"], "filter_p50_ms": f["p50_ms"]}


def skip_reason(manifest: dict | None) -> str | None:
    """Why the nightly has no video section: it needs both models exported (a pipeline is a pair)."""
    exported = {v.get("model") for v in (manifest or {}).get("variants", [])}
    missing = [m for m in ("landmarks", "blendshapes") if m not in exported]
    return f"video needs the landmark and blendshape models exported (missing: {', '.join(missing)})" if missing \
        else None


QUICK_FORMATS = ("tflite",)     # --quick's pipelines: torch's and the mobile files' (the full run: every format)


def nightly_step(artifacts: Path, quick: bool = False) -> dict:
    """The nightly's video section: every pipeline on the test sequences, the calibration, the blink table;
    with --quick torch's and the TFLite pipelines on 4 sequences, the calibration on 1 identity, the blink table
    on 1 held-out sequence."""
    import time
    pipes = pipelines_for(artifacts)
    if quick:
        pipes = [p for p in pipes if p["pipeline"] == "torch.fp32" or p["pipeline"].split(".")[0] in QUICK_FORMATS]
    t0 = time.perf_counter()
    video = measure_video(pipes, quick=quick)
    t1 = time.perf_counter()
    video["calibration"] = neutral_calibration(n_ids=1 if quick else CALIB_IDS)
    t2 = time.perf_counter()
    video["blinks"] = blink_section(quick=quick)
    # where the step's time goes (the nightly's budget plans the step from its total)
    video["step_seconds"] = {"pipelines": round(t1 - t0, 1), "calibration": round(t2 - t1, 1),
                             "blinks": round(time.perf_counter() - t2, 1), "n_pipelines": len(pipes)}
    return video


def blink_section(quick: bool = False, progress=None, detector: str = "auto", choice: bool = False) -> dict:
    """The blink table (``harness.video.blinks``) of torch fp32 on the held-out expression sequences, or
    (``choice``) the dead-zone choice on the calibration ones; a run that fails is {"status": "failed", ...}."""
    from harness.video.blinks import blink_table, choose_dead_zone
    pipe = pipelines_for(None)[0]
    try:
        make = tracker_factory(pipe, detector=detector)
        if choice:
            return choose_dead_zone(make, pipe["pipeline"], progress)
        return blink_table(make, pipe["pipeline"], quick=quick, progress=progress) | {"status": "ok"}
    except Exception as e:
        return {"status": "failed", "reason": f"{type(e).__name__}: {e}".splitlines()[0][:300],
                "pipeline": pipe["pipeline"]}
