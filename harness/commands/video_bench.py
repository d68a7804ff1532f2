"""blendbench video-bench [ARTIFACTS]: jitter / lag / accuracy of the video loop per variant, unfiltered vs
filtered, the neutral-calibration figures and the blink table, (--sweep) the filter grid that chose the defaults,
and (--blink-val) the calibration's dead-zone choice."""
from __future__ import annotations

import json
from pathlib import Path

from models.paths import REPO_ROOT


def register(sub):
    p = sub.add_parser("video-bench", help="Video loop on synthetic 30 FPS sequences: jitter, lag, accuracy, "
                                           "calibration; per variant, unfiltered vs filtered.",
                       description="Renders seeded held-out sequences (cached under .cache/video), runs the video "
                                   "loop (detection, tracking, one landmark pass a frame) with torch fp32 and every "
                                   "variant kind both models were exported in under ARTIFACTS, and writes "
                                   "<out>/video.{json,md} and <out>/trace.png, with the neutral calibration's "
                                   "figures and the blink table (held-out expression sequences: calibrated blink "
                                   "peak, false blinks, rest jitter, against their goals). --sweep runs the filter "
                                   "grid on the validation sequences instead (<out>/sweep.{json,md}).")
    p.add_argument("artifacts", nargs="?", type=Path, help="blendbench export folder (default: torch fp32 only)")
    p.add_argument("--variants", help="comma-separated pipelines, e.g. torch.fp32,onnx.int8-static (default: all); "
                                      "torch.fp32+mirror: each landmark pass averaged with its mirror image's")
    p.add_argument("--quick", action="store_true", help="4 test sequences instead of 11, the blink table on 1 of 3")
    p.add_argument("--no-calibration", action="store_true",
                   help="leave out the calibration figures and the blink table")
    p.add_argument("--blinks-only", action="store_true",
                   help="only the blink table: torch fp32 on the held-out expression sequences (test split, seeds "
                        "100-102; --quick: 100), uncalibrated vs calibrated, false blinks, rest jitter, goals")
    p.add_argument("--blink-val", action="store_true",
                   help="the blink figures of each calibration dead-zone candidate on the calibration sequences "
                        "(val split, seeds 0-2) and the one the written rule picks: <out>/blink_val.json")
    p.add_argument("--sweep", action="store_true", help="filter grid on the validation sequences (torch fp32)")
    p.add_argument("--eye-ceiling", action="store_true",
                   help="the pipeline's eyeBlink reading on a closed eye, on the validation blink sequences (torch "
                        "fp32, default filter): <out>/eye_ceiling.json, what the neutral calibration maps to 1")
    from harness.video.loop import DETECTORS
    p.add_argument("--detector", choices=DETECTORS, default="auto",
                   help="face detector (default auto: the project's when its weights ship, else OpenCV's Haar cascade)")
    p.add_argument("--out", type=Path, default=REPO_ROOT / "reports" / "video", help="output folder")


def run(args) -> int:
    from harness.progress import Steps
    from harness.video.bench import sweep
    from harness.report.video import trace_png

    args.out.mkdir(parents=True, exist_ok=True)
    if args.blink_val:
        return _blink_val(args)
    if args.eye_ceiling:
        from harness.video.bench import measure_eye_ceiling
        with Steps(True, 3, "eye ceiling") as step:
            res = measure_eye_ceiling(progress=step, detector=args.detector)
        (args.out / "eye_ceiling.json").write_text(json.dumps(res, indent=1) + "\n")
        print(json.dumps({k: res[k] for k in ("ceiling", "sequences")}))
        return 0
    if args.sweep:
        with Steps(True, 8, "sweep") as step:
            res = sweep(step)
        (args.out / "sweep.json").write_text(json.dumps(res, indent=1) + "\n")
        (args.out / "sweep.md").write_text(sweep_markdown(res))
        print(sweep_markdown(res))
        return 0
    video = _measure(args)
    rep = {"video": video}
    (args.out / "video.json").write_text(json.dumps(video, indent=1) + "\n")
    png = trace_png(rep)
    if png:
        (args.out / "trace.png").write_bytes(png)
    md = markdown(rep)
    (args.out / "video.md").write_text(md)
    print(md)
    print(f"wrote {args.out}/video.json, video.md" + (", trace.png" if png else ""))
    return 0


def _measure(args) -> dict:
    from harness.progress import Steps
    from harness.video.bench import blink_section, measure_video, neutral_calibration, pipelines_for
    if args.blinks_only and args.no_calibration:
        from models.errors import BadInput
        raise BadInput("--blinks-only with --no-calibration: nothing to measure")
    pipes = [] if args.blinks_only else pipelines_for(args.artifacts, args.variants.split(",") if args.variants
                                                      else None)
    n_blinks = 0 if args.no_calibration else (1 if args.quick else 3)
    n = 0 if args.blinks_only else (5 if args.quick else 11) + len(pipes) + (0 if args.no_calibration else 4)
    with Steps(True, n + n_blinks, "video") as step:
        video = {} if args.blinks_only else measure_video(pipes, quick=args.quick, progress=step,
                                                          detector=args.detector)
        if not args.no_calibration and not args.blinks_only:
            video["calibration"] = neutral_calibration(progress=step, detector=args.detector)
        if not args.no_calibration:
            video["blinks"] = blink_section(quick=args.quick, progress=step, detector=args.detector)
    return video


def _blink_val(args) -> int:
    from harness.progress import Steps
    from harness.video.bench import blink_section
    with Steps(True, 3, "blink choice") as step:
        res = blink_section(progress=step, detector=args.detector, choice=True)
    if res.get("status") == "failed":
        from models.errors import BadInput
        raise BadInput(f"--blink-val: {res['reason']}")
    (args.out / "blink_val.json").write_text(json.dumps(res, indent=1) + "\n")
    from harness.report.video import BLINK_CHOICE_HEADER, blink_choice_rows
    print("\n".join(_md_table(BLINK_CHOICE_HEADER, blink_choice_rows(res))))
    print(f"rule: {res['rule']}\nchosen: k = {res['chosen']:g}\nwrote {args.out}/blink_val.json")
    return 0


def _md_table(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
           ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]


def markdown(rep: dict) -> str:
    from harness.report.video import tables
    lines = []
    for title, header, rows, note in tables(rep):
        lines += [f"## {title}", ""] + _md_table(header, rows) + ["", f"_{note}_", ""]
    return "\n".join(lines)


def sweep_markdown(res: dict) -> str:
    cols = ["filter", "jitter_lm", "ratio_lm", "added_lag_lm_max", "dmne", "jitter_coef", "ratio_coef",
            "added_lag_coef_max", "dmae", "blink_peak"]
    fmt = lambda v: f"{v:.4f}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["## One-Euro sweep on the validation sequences (torch fp32; same min_cutoff/beta for both streams)", ""]
    lines += _md_table(cols, [[fmt(r.get(c)) for c in cols] for r in res["table"]])
    lines += ["", f"_rules: landmarks {res['rules']['landmarks']}, coefficients {res['rules']['coefficients']} "
                  "(largest jitter cut within them)_", "",
              f"chosen: landmarks {res['chosen_landmarks']}, coefficients {res['chosen_coefficients']} "
              "(min_cutoff Hz / beta)", ""]
    return "\n".join(lines)
