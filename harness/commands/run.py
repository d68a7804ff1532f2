"""blendbench run IMAGE: landmarks and blendshapes of one picture, with an overlay; VIDEO.mp4 or FRAMES_DIR:
the video loop (``harness.video_run``), one JSON line per frame."""
from __future__ import annotations

import json
from pathlib import Path


def register(sub):
    p = sub.add_parser("run", help="Image -> landmarks -> blendshapes: top scores and an overlay picture.",
                       description="Crops the face (centred square by default, or --box), runs the landmark model "
                                   "(twice: then on the tracked crop its first landmarks define) and the blendshape model (registered names on torch, or exported .onnx/.tflite "
                                   "files on a harness backend), prints the top blendshapes and saves the "
                                   "landmarks drawn on the image. --json prints landmarks (image pixels, 478x3), "
                                   "the 52 scores and the 3x3 head rotation instead.")
    p.add_argument("image", type=Path, help="picture file (PNG, JPEG, ...), or a video file (.mp4, ...) or folder of "
                                            "frames: then the face is detected, tracked and filtered frame by frame")
    p.add_argument("--box", help="face box x0,y0,x1,y1 in image pixels (default: centred square crop)")
    p.add_argument("--margin", type=float, default=1.8, help="crop side = margin x the box's longer side")
    p.add_argument("--passes", type=int, default=2, choices=(1, 2),
                   help="landmark passes: 2 = box crop, then the tracked crop its landmarks define (default); 1 = box crop")
    p.add_argument("--landmarks", default="landmarks", help="registered model name or .onnx/.tflite file")
    p.add_argument("--blendshapes", default="blendshapes", help="registered model name or .onnx/.tflite file")
    p.add_argument("--backend", help="backend for model files (default: onnxruntime for .onnx, litert for .tflite)")
    p.add_argument("--threads", type=int, default=1, help="engine threads")
    p.add_argument("--overlay", type=Path, help="overlay picture path (default: <image stem>.landmarks.png here); "
                                                "for a video an .mp4 with the landmarks drawn, only when given")
    p.add_argument("--no-overlay", action="store_true", help="do not save the overlay picture")
    p.add_argument("--json", action="store_true", help="print JSON (overlay only if --overlay is given)")
    p.add_argument("--top", type=int, default=8, help="how many blendshapes to print")
    p.add_argument("--time", type=int, default=0, metavar="N", help="also time N runs (p50/p90 per stage)")
    from harness.video_run import add_video_arguments
    add_video_arguments(p)


def run(args) -> int:
    import numpy as np

    from harness.pipeline import Pipeline, crop_for, load_image, overlay, parse_box, save_png
    from harness.video import is_video_input

    if is_video_input(args.image):
        from harness.video_run import run_video
        return run_video(args)
    img = load_image(args.image)
    box = parse_box(args.box) if args.box is not None else None
    crop_for(img, box, args.margin, str(args.image))        # a bad --box/--margin fails before the models load
    pipe = Pipeline(args.landmarks, args.blendshapes, args.backend, args.threads, box, args.margin, args.passes)
    res = pipe(img)
    want_overlay = not args.no_overlay and (args.overlay is not None or not args.json)
    out_path = args.overlay or Path(f"{args.image.stem}.landmarks.png")
    if want_overlay:
        save_png(out_path, overlay(img, res.landmarks, res.crop))
    timing = None
    if args.time > 0:
        runs = [pipe(img).ms for _ in range(args.time)]
        timing = {k: (float(np.percentile([r[k] for r in runs], 50)), float(np.percentile([r[k] for r in runs], 90)))
                  for k in runs[0]}
    if args.json:
        doc = res.to_json()
        if timing:
            doc["timing_ms"] = {k: {"p50": a, "p90": b} for k, (a, b) in timing.items()}
        print(json.dumps(doc))
        return 0
    h, w = img.shape[:2]
    print(f"{args.image}: {w}x{h}, {res.crop.describe()} ({res.passes} landmark pass{'es' if res.passes > 1 else ''}); "
          f"models {pipe.landmark_stage.kind} + {pipe.blendshape_stage.kind}")
    for name, score in res.top(args.top):
        print(f"  {name:<22} {score:.3f}  {'#' * int(round(score * 30))}")
    r = res.rotation                       # R = Rz(roll) Ry(yaw) Rx(pitch), the data engine's convention
    yaw = float(np.degrees(np.arcsin(-np.clip(r[2, 0], -1, 1))))
    pitch = float(np.degrees(np.arctan2(r[2, 1], r[2, 2])))
    roll = float(np.degrees(np.arctan2(r[1, 0], r[0, 0])))
    print(f"  head yaw {yaw:+.0f}, pitch {pitch:+.0f}, roll {roll:+.0f} deg; {res.ms['total']:.1f} ms "
          f"(landmarks {res.ms['landmarks'] + res.ms.get('landmarks_tracked', 0.0):.1f}, "
          f"blendshapes {res.ms['blendshapes']:.1f})")
    if timing:
        print("  timing over", args.time, "runs (p50 / p90 ms): " +
              ", ".join(f"{k} {a:.2f}/{b:.2f}" for k, (a, b) in timing.items()))
    if want_overlay:
        print(f"overlay: {out_path}")
    return 0
