"""blendbench run IMAGE: the faces of one picture, their landmarks and blendshapes, with an overlay; VIDEO.mp4 or
FRAMES_DIR: the video loop (``harness.video.run``), one JSON line per frame."""
from __future__ import annotations

import json
import sys
from pathlib import Path


def register(sub):
    p = sub.add_parser("run", help="Image -> faces -> landmarks -> blendshapes: top scores and an overlay picture.",
                       description="Finds the faces with the face detector (up to --max-faces, best first; or crops "
                                   "--box, or the centred square with --no-detector), runs the landmark model on each "
                                   "(twice: then on the tracked crop its first landmarks define; each pass averaged with "
                                   "its mirror image's) and the blendshape model "
                                   "(registered names on torch, or exported .onnx/.tflite files on a harness backend), "
                                   "prints the top blendshapes and saves the landmarks drawn on the image. --json prints "
                                   "a list of faces, each with its box, detector score, landmarks (image pixels, 478x3), "
                                   "the 52 scores and the 3x3 head rotation instead.")
    p.add_argument("image", type=Path, help="picture file (PNG, JPEG, ...), or a video file (.mp4, ...) or folder of "
                                            "frames: then the face is detected, tracked and filtered frame by frame")
    p.add_argument("--box", help="face box x0,y0,x1,y1 in image pixels (default: the detector's faces)")
    p.add_argument("--max-faces", type=int, default=1, help="most faces to report (default 1, the best)")
    p.add_argument("--no-detector", action="store_true", help="no detection: crop the image's centred square")
    p.add_argument("--margin", type=float, default=1.8, help="crop side = margin x the box's longer side")
    p.add_argument("--passes", type=int, default=2, choices=(1, 2),
                   help="landmark passes: 2 = box crop, then the tracked crop its landmarks define (default); 1 = box crop")
    p.add_argument("--mirror", choices=("on", "off"),
                   help="average each landmark pass with its mirror image's (twice the landmark time, a lower error: "
                        "README 'Mirror averaging'); default on for a picture, off for a video (its frame budget)")
    p.add_argument("--landmarks", default="landmarks",
                   help="registered model name or .onnx/.tflite file (another layout, e.g. MediaPipe's "
                        "face_landmarks_detector.tflite, runs through the adapter `blendbench import` would record)")
    p.add_argument("--definition-adapter", default="auto", metavar="auto|none|FILE.npz",
                   help="map another landmark model's placement of the 146 points into ours before our blendshape "
                        "model (auto: fitted once on renders through --landmarks when that is another model's file, "
                        "kept in .cache/definition)")
    p.add_argument("--blendshapes", default="blendshapes", help="registered model name or .onnx/.tflite file")
    p.add_argument("--backend", help="torch: the registered torch models (shipped weights); else the runtime of the "
                                     "model files (default: the shipped deployment files on the best runtime present, "
                                     "LiteRT XNNPACK first; given files: onnxruntime for .onnx, litert for .tflite)")
    p.add_argument("--threads", type=int, default=1, help="engine threads")
    p.add_argument("--overlay", type=Path, help="overlay picture path (default: <image stem>.landmarks.png here); "
                                                "for a video an .mp4 with the landmarks drawn, only when given")
    p.add_argument("--no-overlay", action="store_true", help="do not save the overlay picture")
    p.add_argument("--json", action="store_true", help="print JSON (overlay only if --overlay is given)")
    p.add_argument("--top", type=int, default=8, help="how many blendshapes to print")
    p.add_argument("--time", type=int, default=0, metavar="N", help="also time N runs (p50/p90 per stage)")
    from harness.video.run import add_video_arguments
    add_video_arguments(p)                 # --detector is shared: on a picture, image_detector() below


def image_detector(which: str) -> str:
    """The detector stage reference of ``--detector`` for a picture: auto / project -> the registered task
    ``detector``; ``mediapipe`` (the packaged fallback), a registered name or an .onnx/.tflite file as given."""
    from models.errors import BadInput
    if which in ("auto", "project"):
        return "detector"
    if which == "haar":
        raise BadInput("--detector haar: only for a video (a picture uses the project's detector or mediapipe)")
    return which


def shipped_refs(args, detector: str | None, log=None) -> tuple[dict, dict, str | None]:
    """(files {task: ShippedFile}, io {task: (inputs, outputs)}, detector ref): the deployment file of each stage
    left at its default (``harness.pipeline.shipped``), written into ``args.landmarks`` / ``args.blendshapes``;
    nothing with ``--backend torch``. The detector ref is the shipped detector file's for ``--detector`` auto."""
    if args.backend == "torch":
        return {}, {}, detector
    from harness.pipeline.shipped import shipped_files
    tasks = [t for t in ("landmarks", "blendshapes") if getattr(args, t) == t]
    tasks += ["detector"] if detector == "detector" else []
    if not tasks:
        return {}, {}, detector
    files = shipped_files(tasks, args.backend, log=log)
    for t in ("landmarks", "blendshapes"):
        if t in files:
            setattr(args, t, str(files[t].path))
    if "detector" in files:
        detector = str(files["detector"].path)
    return files, {t: (list(f.inputs), list(f.outputs)) for t, f in files.items()}, detector


def default_pipeline(threads: int = 1, backend: str | None = None, log=None):
    """(Pipeline, files): what ``blendbench run IMAGE`` builds with no model options (the shipped files, the
    detector, two landmark passes, mirror averaging)."""
    from types import SimpleNamespace

    from harness.pipeline import Pipeline
    args = SimpleNamespace(landmarks="landmarks", blendshapes="blendshapes", backend=backend)
    files, io, detector = shipped_refs(args, "detector", log=log)
    pipe = Pipeline(args.landmarks, args.blendshapes, None if backend == "torch" else backend, threads,
                    detector=detector, io=io)
    return pipe, files


def ran_record(pipe, files: dict, search: dict | None = None) -> dict:
    """What a run ran: each stage's engine and file (path, sha256, variant, why chosen), the detector's search."""
    stages = {"landmarks": pipe.landmark_stage.kind, "blendshapes": pipe.blendshape_stage.kind}
    if pipe.detector_stage is not None:
        stages["detector"] = pipe.detector_stage.kind
    doc = {"stages": stages, "files": {t: f.to_json() for t, f in files.items()}}
    if search:
        doc["detector_search"] = search
    return doc


def _angles(r) -> tuple[float, float, float]:
    import numpy as np
    yaw = float(np.degrees(np.arcsin(-np.clip(r[2, 0], -1, 1))))   # R = Rz(roll) Ry(yaw) Rx(pitch)
    pitch = float(np.degrees(np.arctan2(r[2, 1], r[2, 2])))
    roll = float(np.degrees(np.arctan2(r[1, 0], r[0, 0])))
    return yaw, pitch, roll


def run(args) -> int:
    import numpy as np

    from harness.pipeline import Pipeline, crop_for, load_image, overlay_faces, parse_box, save_png
    from harness.video.loop import is_video_input
    from models.errors import BadInput

    if is_video_input(args.image):
        from harness.video.run import run_video
        def prepare():          # run_video calls it once the frames are readable: a bad video exports nothing
            _, _, det_file = shipped_refs(args, "detector" if args.detector in ("auto", "project") else None)
            if det_file not in (None, "detector"):
                args.shipped_detector = det_file
            if args.backend == "torch":
                args.backend = None             # registered names run on torch as they are
        args.prepare_shipped = prepare
        return run_video(args)
    if args.max_faces < 1:
        raise BadInput(f"--max-faces {args.max_faces}: must be at least 1")
    img = load_image(args.image)
    box = parse_box(args.box) if args.box is not None else None
    crop_for(img, box, args.margin, str(args.image))        # a bad --box/--margin fails before the models load
    detector = None if (box is not None or args.no_detector) else image_detector(args.detector)
    files, io, detector = shipped_refs(args, detector, log=lambda m: print(m, file=sys.stderr, flush=True))
    backend = None if args.backend == "torch" else args.backend
    pipe = Pipeline(args.landmarks, args.blendshapes, backend, args.threads, box, args.margin, args.passes,
                    detector=detector, mirror=args.mirror != "off", io=io)
    from harness.pipeline.definition import pipeline_definition
    pipe.definition = pipeline_definition(pipe, args.definition_adapter,
                                          log=lambda m: print(m, file=sys.stderr, flush=True))
    if pipe.definition_note:
        print(pipe.definition_note, file=sys.stderr)
    faces = pipe.faces(img, args.max_faces)
    ran = ran_record(pipe, files, pipe.search)
    want_overlay = not args.no_overlay and (args.overlay is not None or not args.json)
    out_path = args.overlay or Path(f"{args.image.stem}.landmarks.png")
    if want_overlay:
        save_png(out_path, overlay_faces(img, faces))
    timing = None
    if args.time > 0:
        runs = [pipe.faces(img, args.max_faces) for _ in range(args.time)]
        runs = [r[0].ms for r in runs if r]
        timing = {k: (float(np.percentile([r[k] for r in runs], 50)), float(np.percentile([r[k] for r in runs], 90)))
                  for k in (runs[0] if runs else {})}
    if args.json:
        doc = [{**f.to_json(), "ran": ran} for f in faces]
        if timing and doc:                  # the per-stage times are the best face's
            doc[0]["timing_ms"] = {k: {"p50": a, "p90": b} for k, (a, b) in timing.items()}
        print(json.dumps(doc))
        return 0
    h, w = img.shape[:2]
    how = f"detector {pipe.detector_stage.kind}" if pipe.detector_stage else ("--box" if box else "centred crop")
    print(f"{args.image}: {w}x{h}, {len(faces)} face{'s' if len(faces) != 1 else ''} ({how}); "
          f"models {pipe.landmark_stage.kind} + {pipe.blendshape_stage.kind}")
    for t, f in files.items():
        print(f" {t}: {f.path} ({f.format}.{f.precision}, sha256 {f.sha256[:12]}, {f.runtime}; {f.why})")
    if pipe.search:
        print(f" detector searched {pipe.search['views']} view{'s' if pipe.search['views'] > 1 else ''} "
              f"({pipe.search['why']})")
    for n, res in enumerate(faces, 1):
        found = f", score {res.score:.2f}" if res.score is not None else ""
        mirrored = ", each with its mirror image" if res.mirror else ""
        print(f" face {n}: {res.crop.describe()} ({res.passes} landmark pass{'es' if res.passes > 1 else ''}"
              f"{mirrored}{found})")
        for name, score in res.top(args.top):
            print(f"  {name:<22} {score:.3f}  {'#' * int(round(score * 30))}")
        yaw, pitch, roll = _angles(res.rotation)
        print(f"  head yaw {yaw:+.0f}, pitch {pitch:+.0f}, roll {roll:+.0f} deg; {res.ms['total']:.1f} ms "
              f"(landmarks {res.ms['landmarks'] + res.ms.get('landmarks_tracked', 0.0):.1f}, "
              f"blendshapes {res.ms['blendshapes']:.1f}"
              + (f", detector {res.ms['detect']:.1f}" if "detect" in res.ms else "") + ")")
    if not faces:
        print("  no face found (try --box x0,y0,x1,y1 or --no-detector)")
    if timing:
        print("  timing over", args.time, "runs (p50 / p90 ms): " +
              ", ".join(f"{k} {a:.2f}/{b:.2f}" for k, (a, b) in timing.items()))
    if want_overlay:
        print(f"overlay: {out_path}")
    return 0
