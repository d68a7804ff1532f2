"""The video measurements as report tables and figures (the nightly report's "video" section and
``blendbench video-bench``'s reports/video/ files), rendered from the stored data only."""
from __future__ import annotations

import io

from harness.cells import cell

COLUMNS = [("pipeline", "pipeline"), ("filter", "filter"), ("jitter_lm", "jitter lm % IOD"),
           ("jitter_coef", "jitter coef"), ("added_lag_lm", "lag lm (max)"),
           ("added_lag_coef", "lag coef (max)"), ("lag_lm", "lag lm vs truth"), ("lag_coef", "lag coef vs truth"),
           ("mne", "MNE %"), ("coef_mae", "coef MAE"), ("blink_peak", "blink peak"), ("tracked", "tracked")]
NOTE = ("still sequences: jitter = frame-to-frame RMS of the 146 landmarks (% IOD; the truth's own sway: "
        "{tl}) and of the 52 scores (truth {tc}); steps and ramps: lag (frames at 30 FPS) the filter adds (cross-"
        "correlation of filtered with raw; mean, worst in brackets) and of the output against the truth; moving "
        "sequences: MNE of the 146 landmarks, MAE of the 52 scores; blink peak: mean eyeBlink maximum (truth 1)")


def video_rows(video: dict) -> list[list[str]]:
    out = []
    for r in video.get("rows", []):
        if r.get("status") != "ok":
            out.append([r["pipeline"], r["filter"], f"{r.get('status')}: {r.get('reason', '')}"] + [""] * 9)
            continue
        cells = []
        for k, _ in COLUMNS:
            if k in ("added_lag_lm", "added_lag_coef"):
                cells.append(f"{cell(r.get(k), 2)} ({cell(r.get(k + '_max'), 2)})")
            elif k in ("lag_lm", "lag_coef"):
                cells.append(cell(r.get(k), 2))
            elif k == "jitter_coef":
                cells.append(cell(r.get(k), 4))
            else:
                cells.append(cell(r.get(k)))
        out.append(cells)
    return out


def goal_rows(video: dict) -> list[list[str]]:
    """Per pipeline: the default filter against the issue's goal (>= 3x jitter cut, <= 1 frame, <= +0.1 pp)."""
    by = {(r["pipeline"], r["filter"]): r for r in video.get("rows", []) if r.get("status") == "ok"}
    out = []
    for (pipe, f), r in by.items():
        raw = by.get((pipe, "none"))
        if f == "none" or raw is None:
            continue
        cut_lm = raw["jitter_lm"] / r["jitter_lm"] if r.get("jitter_lm") else None
        cut_co = raw["jitter_coef"] / r["jitter_coef"] if r.get("jitter_coef") else None
        lag = max(r.get("added_lag_lm_max") or 0, r.get("added_lag_coef_max") or 0)
        dmne = r["mne"] - raw["mne"] if r.get("mne") is not None else None
        ok = (cut_lm or 0) >= 3 and (cut_co or 0) >= 3 and lag <= 1 and dmne is not None and dmne <= 0.1
        out.append([pipe, f, cell(cut_lm, 2), cell(cut_co, 2), cell(lag, 2), f"{dmne:+.3f}" if dmne is not None else "–",
                    "PASS" if ok else "FAIL"])
    return out


def calibration_rows(cal: dict) -> list[list[str]]:
    out = []
    for k, title in (("full_pipeline", f"full pipeline ({cal.get('pipeline')}) on renders"),
                     ("true_landmarks", "blendshape model on the true landmarks")):
        m = cal.get(k)
        if not m:
            continue
        ok = (m["rest_max_cal"] <= 0.05 and m["blink_cal"] >= 0.8 and abs(m["smile_cal"] - m["smile_uncal"]) <= 0.1
              and abs(m["jaw_cal"] - m["jaw_uncal"]) <= 0.1)
        out.append([title, f"{m['rest_max_uncal']:.3f} → {m['rest_max_cal']:.3f}",
                    f"{m['rest_offset_uncal']:.3f} → {m['rest_offset_cal']:.3f}",
                    f"{m['blink_uncal']:.3f} → {m['blink_cal']:.3f}", f"{m['smile_uncal']:.3f} → {m['smile_cal']:.3f}",
                    f"{m['jaw_uncal']:.3f} → {m['jaw_cal']:.3f}", "PASS" if ok else "FAIL"])
    return out


CAL_HEADER = ["input", "rest max (uncal → cal)", "rest, offset shapes", "blink peak", "smile peak", "jawOpen peak",
              "bars"]
CAL_NOTE = ("held-out identities with a rest offset (jawOpen, mouthFunnel, mouthPucker, eyeBlink L/R); calibrated "
            "on the first {n} frames; rest = mean over the later rest frames (max over the 51 shapes, _neutral left out); bars: rest ≤ 0.05, "
            "blink ≥ 0.8 (it holds by construction: a reading at the eye ceiling maps to 1; the blink table scores "
            "what that costs on held-out sequences), smile and jawOpen peaks within 0.1 of uncalibrated")


BLINK_HEADER = ["measure", "uncalibrated", "calibrated", "calibrated / uncalibrated", "goal", "pass/fail"]
BLINK_CHOICE_HEADER = ["dead zone k", "blink peak cal", "false blinks", "rest jitter ratio", "all goals", "chosen"]


def _verdict(ok) -> str:
    return "–" if ok is None else ("PASS" if ok else "FAIL")


def _rate(false, n) -> str:
    return "–" if not n or false is None else f"{100 * false / n:.1f} % ({false}/{n})"


def blink_rows(b: dict) -> list[list[str]]:
    """The blink table: each figure uncalibrated and calibrated beside its goal (from the stored goals)."""
    if b.get("status") == "failed":
        return [["blink table", f"failed: {b.get('reason', '')}", "", "", "", ""]]
    g, ok, n = b.get("goals", {}), b.get("passed", {}), b.get("counted_frames")
    ratio = b.get("rest_jitter_ratio")
    return [["blink peak (median over blinks and eyes)", cell(b.get("blink_uncal")), cell(b.get("blink_cal")), "–",
             f"calibrated ≥ {g.get('blink_cal', '?')}", _verdict(ok.get("blink_cal"))],
            ["false blinks (frames with true eyeBlink < 0.2)", _rate(b.get("false_blinks_uncal"), n),
             _rate(b.get("false_blinks"), n), "–",
             f"calibrated ≤ {100 * g['false_blink_rate']:g} %" if "false_blink_rate" in g else "?",
             _verdict(ok.get("false_blink_rate"))],
            ["rest jitter, eyeBlink L/R (RMS frame-to-frame)", cell(b.get("rest_jitter_uncal"), 4),
             cell(b.get("rest_jitter_cal"), 4), "–" if ratio is None else f"{ratio:.2f}×",
             f"≤ {g.get('rest_jitter_ratio', '?')}× uncalibrated", _verdict(ok.get("rest_jitter_ratio"))]]


def blink_note(b: dict) -> str:
    if b.get("status") == "failed":
        return "the blink table did not run"
    which = ("held-out" if b.get("held_out") else "calibration (NOT held-out)")
    segs = ", ".join(f"{k} {f}/{n}" for k, (f, n) in (b.get("false_by_segment") or {}).items() if n)
    return (f"{b.get('pipeline')} on {len(b.get('sequences', []))} {which} expression sequences "
            f"({', '.join(b.get('sequences', []))}: {b.get('split')} split, seeds "
            f"{', '.join(str(x) for x in b.get('seeds', []))}; {b.get('apart_from', '')}), {b.get('frames')} frames "
            f"each: rest, a blink, a smile, a jaw "
            f"opening, a head turn with a blink, rest; default filter on both arms; calibrated on the first "
            f"{b.get('calib_frames')} tracked frames (dead zone k = {b.get('dead_zone', 0):g}), only later frames "
            f"count. Blink peak: per blink and eye, the highest output on the frames whose true eyeBlink ≥ 0.8, "
            f"median over {b.get('blinks')}; false blinks: frames whose true eyeBlink < 0.2 (both eyes) where either "
            f"eyeBlink > 0.5 (calibrated, by segment: {segs}); rest jitter on rest frames away from the events. "
            f"{b.get('seconds')} s")


def blink_choice_rows(res: dict) -> list[list[str]]:
    """``video-bench --blink-val``: each dead-zone candidate's figures on the calibration sequences."""
    out = []
    for r in res.get("candidates", []):
        ratio = r.get("rest_jitter_ratio")
        out.append([f"{r['dead_zone']:g}", cell(r.get("blink_cal")),
                    _rate(r.get("false_blinks"), r.get("counted_frames")),
                    "–" if ratio is None else f"{ratio:.2f}×", _verdict(all(r.get("passed", {}).values())),
                    "yes" if r["dead_zone"] == res.get("chosen") else ""])
    return out


def tables(rep: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """(title, header, rows, note) of the video section of a report (none when the run has no video data)."""
    video = rep.get("video")
    if not video:
        return []
    ok = [r for r in video.get("rows", []) if r.get("status") == "ok"]
    tl = cell(ok[0].get("jitter_lm_truth"), 3) if ok else "–"
    tc = cell(ok[0].get("jitter_coef_truth"), 4) if ok else "–"
    out = [("Video: jitter, lag, accuracy (unfiltered vs filtered)", [h for _, h in COLUMNS], video_rows(video),
            NOTE.format(tl=tl, tc=tc) + f"; {len(video.get('sequences', []))} test sequences; detector: "
            f"{video.get('detector', '?')}")] if video.get("rows") else []
    goals = goal_rows(video)
    if goals:
        out.append(("Video: default filter vs the goal", ["pipeline", "filter", "jitter cut lm", "jitter cut coef",
                                                          "worst lag (frames)", "ΔMNE pp", "goal"], goals,
                    "goal: ≥ 3× jitter cut (landmarks and scores), ≤ 1 frame of added lag, ≤ +0.1 pp MNE"))
    if video.get("calibration"):
        cal = video["calibration"]
        out.append(("Video: neutral calibration", CAL_HEADER, calibration_rows(cal), CAL_NOTE.format(n=cal["frames"])))
    if video.get("blinks"):
        out.append(("Video: blink table (calibrated blinks, false blinks, rest jitter)", BLINK_HEADER,
                    blink_rows(video["blinks"]), blink_note(video["blinks"])))
    secs = video.get("step_seconds")
    if secs:
        out.append(("Video step: where its seconds go", ["part", "seconds"],
                    [[k, cell(v, 1)] for k, v in secs.items() if k != "n_pipelines"],
                    f"{secs.get('n_pipelines')} pipelines on the test sequences, then the calibration and the "
                    "blink table (torch fp32)"))
    return out


def trace_png(rep: dict) -> bytes | None:
    """One coefficient over a still and a step sequence: truth, raw, filtered."""
    tr = (rep.get("video") or {}).get("traces")
    if not tr or not tr.get("sequences"):
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    seqs = tr["sequences"]
    fig = Figure(figsize=(6 * len(seqs), 3.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(seqs), squeeze=False)
    for ax, (name, doc) in zip(axes[0], seqs.items()):
        t = [i / 30.0 for i in range(len(doc["truth"]))]
        ax.plot(t, doc["truth"], color="k", lw=2, label="truth")
        ax.plot(t, doc["raw"], color="tab:red", lw=1, alpha=0.8, label="raw")
        for k, v in doc.items():
            if k not in ("truth", "raw"):
                ax.plot(t, v, color="tab:blue", lw=1.4, label=f"filtered ({k})")
        ax.set_title(f"{tr['coefficient']}: {name}")
        ax.set_xlabel("time (s, 30 FPS)")
        if name.startswith("still"):
            vals = doc["raw"] + doc["truth"]
            lo, hi = min(vals), max(vals)
            ax.set_ylim(lo - 0.01, hi + 0.01)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()
