"""``blendbench run VIDEO.mp4|FRAMES_DIR``: the video loop over a stream, one JSON line per frame (--json)
or one line per tracking event and a summary."""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from models.errors import BadInput


def add_video_arguments(p) -> None:
    from harness.video.filters import DEFAULTS, FILTERS
    lm, co = DEFAULTS.landmarks, DEFAULTS.coeffs
    g = p.add_argument_group("video (a video file or a folder of frames as input)")
    g.add_argument("--filter", choices=FILTERS, default="one-euro",
                   help=f"temporal filter of landmarks and scores (default one-euro: landmarks min_cutoff "
                        f"{lm.min_cutoff:g} Hz, beta {lm.beta:g} per IOD/s; scores min_cutoff {co.min_cutoff:g} Hz, "
                        f"beta {co.beta:g}; d_cutoff 1 Hz; chosen by `blendbench video-bench --sweep`)")
    g.add_argument("--calibrate-neutral", metavar="N|IMAGE",
                   help="map the user's rest scores to 0 (1 stays 1): the median of the first N frames, or of a "
                        "neutral picture")
    from harness.video.loop import DETECTORS
    g.add_argument("--detector", default="auto", metavar="|".join(DETECTORS) + "|mediapipe|NAME|FILE",
                   help="face detector: for a video, of the first frame and re-detection (" + ", ".join(DETECTORS) +
                        "; auto = the project's (task detector) when its weights ship, else OpenCV's Haar cascade); "
                        "for a picture, auto/project = the project's, mediapipe = MediaPipe's BlazeFace (packaged "
                        "fallback), or a registered name / .onnx / .tflite file (default auto)")
    g.add_argument("--fps", type=float, help="frame rate (default: the video's, 30 for a frames folder)")
    g.add_argument("--max-frames", type=int, help="stop after this many frames")


def _calibration(arg, pipe):
    from harness.video.filters import NeutralCalibration, eye_ceiling
    if arg is None:
        return None
    try:
        n = int(arg)
    except ValueError:
        n = None
    if n is not None:
        if n < 1:
            raise BadInput(f"--calibrate-neutral {arg}: need at least one frame")
        return NeutralCalibration(n, ceiling=eye_ceiling())
    from harness.pipeline import load_image
    res = pipe(load_image(arg))
    return NeutralCalibration(rest=np.array(list(res.blendshapes.values())), ceiling=eye_ceiling())


def run_video(args) -> int:
    from harness.video.filters import filter_config
    from harness.pipeline import Pipeline
    from harness.pipeline.definition import pipeline_definition
    from harness.video.loop import VideoTracker, default_detector, open_frames
    if args.box is not None:
        raise BadInput("--box: not used for a video (the detector finds the face on the first frame)")
    if args.max_frames is not None and args.max_frames < 1:
        raise BadInput(f"--max-frames {args.max_frames}: must be at least 1")
    if args.fps is not None and not (0 < args.fps < 1000):
        raise BadInput(f"--fps {args.fps:g}: must be in (0, 1000)")
    cfg = filter_config(args.filter)
    src = open_frames(args.image, args.fps)                 # a bad file fails before the models load
    prepare = getattr(args, "prepare_shipped", None)         # blendbench run: its shipped files, now
    if prepare is not None:
        prepare()
    writer = _OverlayWriter(args.overlay, src.fps) if args.overlay is not None else None
    det, margin, det_name = default_detector(args.detector)
    shipped = getattr(args, "shipped_detector", None)     # blendbench run: the deployment file of the same detector
    if shipped is not None and det_name == "blendbench detector":
        from harness.pipeline.detect import DetectorStage
        stage = DetectorStage(shipped, None if args.backend == "torch" else args.backend, args.threads)
        det, det_name = stage.frame_detector(), f"blendbench detector ({stage.kind})"
    mirror = args.mirror == "on"          # a video: off unless asked (the frame budget)
    # the picture pipeline's stages: another layout's file runs through its import adapter, and another landmark
    # model's points reach our blendshape model through the definition adapter, as on a picture
    pipe = Pipeline(args.landmarks, args.blendshapes, args.backend, args.threads, mirror=mirror)
    pipe.definition = pipeline_definition(pipe, args.definition_adapter,
                                          log=lambda m: print(m, file=sys.stderr, flush=True))
    if pipe.definition_note:
        print(pipe.definition_note, file=sys.stderr)
    lm, bs = pipe.landmark_stage, pipe.blendshape_stage
    cal = _calibration(args.calibrate_neutral, pipe)
    tracker = VideoTracker(lm, bs, det, margin, cfg, src.fps, cal, mirror, pipe.definition)
    names = tracker.names
    if not args.json:
        print(f"{src.path}: {src.declared or '?'} frames at {src.fps:g} FPS; detector {det_name}; {cfg.describe()}; "
              f"models {lm.kind} + {bs.kind}")
    counts = {"frames": 0, "detected": 0, "tracked": 0, "none": 0, "lost": 0}
    t0 = time.perf_counter()
    for img in src.frames:
        r = tracker(img)
        if writer:
            writer.add(img, r)
        counts["frames"] += 1
        counts[r.source] += 1
        counts["lost"] += int(r.lost)
        if args.json:
            print(json.dumps(r.to_json(names, src.fps)))
        elif r.source == "detected" or r.lost:
            what = ("tracking lost, " if r.lost else "") + (f"face detected (track {r.track})" if r.face else "no face")
            print(f"  frame {r.index}: {what}")
        if args.max_frames and counts["frames"] >= args.max_frames:
            break
    secs = time.perf_counter() - t0
    if writer:
        writer.close()
    if not args.json:
        print(f"{counts['frames']} frames in {secs:.1f} s ({counts['frames'] / max(secs, 1e-9):.1f} frames/s): "
              f"{counts['detected']} detected, {counts['tracked']} tracked, {counts['none']} without a face, "
              f"tracking lost {counts['lost']} times" + (f"; overlay video: {args.overlay}" if writer else ""))
    sys.stdout.flush()
    return 0


class _OverlayWriter:
    """The frames with the filtered landmarks drawn (``harness.pipeline.overlay``) and the source, as an mp4."""

    def __init__(self, path, fps: float):
        import cv2
        if not str(path).lower().endswith(".mp4"):
            raise BadInput(f"--overlay {path}: a video's overlay is an .mp4 file")
        self.path, self.fps, self.vw = path, fps, None
        self.cv2 = cv2

    def add(self, img, r) -> None:
        from harness.pipeline import overlay
        cv2 = self.cv2
        pic = overlay(img, r.landmarks if r.face else np.zeros((0, 3)))
        label = f"{r.index} {r.source}" + (" (lost)" if r.lost else "")
        cv2.putText(pic, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        if self.vw is None:
            h, w = pic.shape[:2]
            self.vw = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(self.fps), (w, h))
            if not self.vw.isOpened():
                raise BadInput(f"--overlay {self.path}: cannot write an mp4 here")
        self.vw.write(np.ascontiguousarray(pic[..., ::-1]))

    def close(self) -> None:
        if self.vw is not None:
            self.vw.release()
