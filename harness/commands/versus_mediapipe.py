"""blendbench versus-mediapipe IMAGES...: our default picture and video paths against MediaPipe's FaceLandmarker
task on the same pictures, one interleaved run (``harness.pipeline.versus``)."""
from __future__ import annotations

import json
import sys
from pathlib import Path


def register(sub):
    p = sub.add_parser("versus-mediapipe", help="Time our default run path against MediaPipe's FaceLandmarker task.",
                       description="On the same pictures, in one interleaved run: `blendbench run`'s default path "
                                   "(the shipped files on LiteRT, 1 thread) and MediaPipe's own FaceLandmarker task "
                                   "(IMAGE mode; VIDEO mode on the picture as a still video), both pinned to one CPU. "
                                   "Prints p50 / p90 per side (ours per stage) and the ratios ours / MediaPipe. "
                                   "Needs the mediapipe side environment (blendbench setup-runtimes).")
    p.add_argument("images", type=Path, nargs="+", help="picture files")
    p.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--runs", type=int, default=10, help="timed IMAGE-mode calls per side, picture and round")
    p.add_argument("--frames", type=int, default=40, help="timed VIDEO-mode frames per side, picture and round")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls / frames before those")
    p.add_argument("--no-pin", action="store_true", help="do not pin both sides to one CPU")
    p.add_argument("--json", type=Path, help="also write the whole result here")


def run(args) -> int:
    from harness.commands.run import default_pipeline
    from harness.machine import machine_line
    from harness.pipeline.versus import compare_with_mediapipe, one_cpu
    from models.errors import BadInput
    for n in ("repeats", "runs", "frames"):
        if getattr(args, n) < 1:
            raise BadInput(f"--{n} {getattr(args, n)}: must be at least 1")
    for p in args.images:
        if not p.is_file():
            raise BadInput(f"{p}: image file not found")
    from harness.runtimes import MEDIAPIPE
    if not MEDIAPIPE.ready():
        print(f"skipped: the mediapipe side environment is not set up at {MEDIAPIPE.root} "
              f"(blendbench setup-runtimes --only mediapipe)")
        return 1 if _under_ci() else 0
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    pipe, files = default_pipeline(1, log=log)
    res = compare_with_mediapipe(args.images, pipe, lambda: video_tracker(pipe), args.repeats, args.runs, args.frames, args.warmup,
                  None if args.no_pin else one_cpu(), log=log)
    res["ours"] = {t: f.to_json() for t, f in files.items()}
    print(f"machine: {machine_line(res['machine'])}; mediapipe {res['mediapipe']}; pinned to cpu {res['cpu']}")
    print(f"{'picture':<20} {'mode':<6} {'ours p50/p90 ms':>16} {'mediapipe p50/p90':>18} {'ratio':>6} "
          f"{'cpu ms ours/mp':>15} {'ratio':>6}  ours per stage (p50 ms)")
    for r in res["pictures"]:
        for mode in ("image", "video"):
            o, m, mc = r[mode]["ours"], r[mode]["mediapipe"], r[mode]["mediapipe_cpu"]
            e, c = o["end_to_end"], o["end_to_end_cpu"]
            stages = ", ".join(f"{k} {v['p50_ms']:.1f}" for k, v in o.items() if not k.startswith("end_to_end"))
            print(f"{Path(r['picture']).name:<20} {mode:<6} {e['p50_ms']:>7.1f}/{e['p90_ms']:<8.1f} "
                  f"{m['p50_ms']:>8.1f}/{m['p90_ms']:<9.1f} {r[mode]['ratio_p50']:>6.2f} "
                  f"{c['p50_ms']:>7.1f}/{mc['p50_ms']:<7.1f} {r[mode]['ratio_cpu_p50']:>6.2f}  {stages}")
        print(f"{'':<28} faces found: ours {r['faces'].get('ours')}, mediapipe {r['faces'].get('mediapipe')}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


def video_tracker(pipe):
    """The video loop ``blendbench run VIDEO`` runs, on ``pipe``'s stages: its detector for the first frame and
    re-detection, one landmark pass a frame, no mirror, the default filter."""
    from harness.video.loop import VideoTracker
    return VideoTracker(pipe.landmark_stage, pipe.blendshape_stage, pipe.detector_stage.frame_detector(),
                        pipe.margin, mirror=False)


def _under_ci() -> bool:
    import os
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")
