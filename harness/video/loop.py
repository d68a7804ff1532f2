"""Video mode: frames in, one face tracked across them, filtered landmarks and blendshapes out.

Per frame (``VideoTracker``), as MediaPipe's face landmarker runs a stream:
- no face tracked: the detector (``detect``) looks for one; a found box gives a
  box crop, its landmarks a tracked crop and a second landmark pass (a
  detection frame costs two passes, as a still image does);
- a face tracked: the previous frame's raw landmarks make the tracked crop
  (``harness.pipeline.TrackedCrop``: eyes level, centred, scaled) and one
  landmark pass gives this frame's: one landmark pass a frame;
- landmarks whose inter-ocular distance is under ``MIN_IOD_PX`` are no face (the project's detector, which
  finds small faces, gave a box of a few pixels at the frame's edge as a face came back in: a 2.6-px "face",
  lost on the next frame and found again, 14 frames running);
- tracking is lost when under ``MIN_INSIDE`` of the new landmarks lie inside the
  frame (the face left it), when the face's size jumps by more than
  ``MAX_SCALE_JUMP`` in one frame, or the landmarks are not finite; the
  detector then runs on the same frame (and on every frame until it finds a
  face), and the filters restart. The landmark model has no face-presence
  score, so a face that vanishes inside the frame (a cut, an occluder) is
  caught by the crop's appearance: when the tracked crop's 32 x 32 grey
  thumbnail correlates with the previous frame's by less than ``MIN_NCC``
  (at 30 FPS a tracked face changes little between frames), the detector
  checks the frame, and tracking goes on only if a face box holds the
  landmarks' centre;
- the blendshape model reads the raw 146 landmarks; landmarks (478 x 3, the
  speed in IODs) and the 52 scores are then filtered (``harness.video.filters``); the
  optional neutral calibration maps the user's rest scores to 0. The crop of
  the next frame is made from the raw landmarks, so the filter never delays
  tracking.

Frames come from a video file (OpenCV's FFmpeg reader) or a folder of pictures
(sorted by name). A file that is missing, not a video, empty or truncated (fewer
frames decode than its header declares) is a ``BadInput``; the frames decoded
before a truncation are still processed and emitted.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from models.errors import BadInput

MIN_INSIDE = 0.5
MIN_IOD_PX = 8.0
MAX_SCALE_JUMP = 1.5
MIN_NCC = 0.6
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff", ".ppm")
DEFAULT_FPS = 30.0


# ---- frames -------------------------------------------------------------------------------------
@dataclass
class FrameSource:
    """An iterator of (H, W, 3) uint8 RGB frames with the stream's frame rate and declared length."""
    path: Path
    fps: float
    declared: int | None
    frames: Iterator[np.ndarray]


def is_video_input(path: Path) -> bool:
    try:
        is_dir = path.is_dir()
    except OSError:        # a name the file system refuses (too long): not a folder; the image reader says why
        is_dir = False
    return is_dir or path.suffix.lower() in VIDEO_SUFFIXES


def open_frames(path: str | Path, fps: float | None = None) -> FrameSource:
    p = Path(path)
    if not p.exists():
        raise BadInput(f"{p}: video file or frames folder not found")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in FRAME_SUFFIXES and f.is_file())
        if not files:
            raise BadInput(f"{p}: no frames ({'/'.join(FRAME_SUFFIXES)} files) in the folder")
        from harness.pipeline import load_image
        return FrameSource(p, fps or DEFAULT_FPS, len(files), (load_image(f) for f in files))
    return _video_frames(p, fps)


def _video_frames(p: Path, fps: float | None) -> FrameSource:
    import os

    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")   # FFmpeg's own messages: our error line says it all
    import cv2
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    if not p.is_file():
        raise BadInput(f"{p}: not a regular file")
    if p.stat().st_size == 0:
        raise BadInput(f"{p}: empty file")
    cap = cv2.VideoCapture(str(p), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise BadInput(f"{p}: not a video OpenCV/FFmpeg can decode (unknown format, or truncated before its "
                       "index)")
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) or None
    rate = fps or float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    rate = rate if 0 < rate < 1000 else DEFAULT_FPS
    ok, first = cap.read()
    if not ok or first is None:
        cap.release()
        raise BadInput(f"{p}: no decodable frame (corrupt or truncated video)")

    def gen():
        n, frame = 0, first
        try:
            while frame is not None:
                n += 1
                yield np.ascontiguousarray(frame[..., ::-1])
                ok, frame = cap.read()
                frame = frame if ok else None
        finally:
            cap.release()
        if declared and n < declared - 1:       # containers may round the count by one
            raise BadInput(f"{p}: truncated or corrupt video: {n} of {declared} frames decoded")
    return FrameSource(p, rate, declared, gen())


# ---- detection ----------------------------------------------------------------------------------
Detector = Callable[[np.ndarray], list]     # frame -> [((x0, y0, x1, y1), score), ...], best first

HAAR_MARGIN = 1.8        # crop side / box side for OpenCV's frontal-face cascade boxes (about 2 IODs wide)


def haar_detector(min_side: int = 40) -> Detector:
    """OpenCV's packaged frontal-face Haar cascade (``cv2.data``): the stand-in face detector while the
    project's own (task ``detector``) has no shipped weights. Score = the cascade's level weight."""
    import cv2
    path = Path(cv2.data.haarcascades) / "haarcascade_frontalface_default.xml"
    cascade = cv2.CascadeClassifier(str(path))
    if cascade.empty():
        raise BadInput(f"{path}: cannot load OpenCV's face cascade")

    def detect(frame: np.ndarray) -> list:
        gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        boxes, _, weights = cascade.detectMultiScale3(gray, 1.1, 5, minSize=(min_side, min_side),
                                                      outputRejectLevels=True)
        found = [((float(x), float(y), float(x + w), float(y + h)), float(s))
                 for (x, y, w, h), s in zip(np.asarray(boxes).reshape(-1, 4), np.asarray(weights).reshape(-1))]
        return sorted(found, key=lambda b: -b[1])
    return detect


def project_detector() -> Detector | None:
    """The project's face detector (task ``detector``, ``models.detector.detect.detect_faces``) when its weights
    are shipped, else None."""
    try:
        from models.registry import get_model
        spec = get_model("detector")
    except (ImportError, KeyError):
        return None
    if not spec.weights or not Path(spec.weights).is_file():
        return None
    from models.detector.detect import detect_faces
    return lambda frame: [(d.box, d.score) for d in detect_faces(frame, 1)]


DETECTORS = ("auto", "project", "haar")


def default_detector(which: str = "auto") -> tuple[Detector, float, str]:
    """(detector, crop margin, name). "project": the project's detector (task ``detector``; boxes = the 478
    landmarks' extent, crop side 1.8x as ``blendbench run --box``); "haar": OpenCV's cascade; "auto": the
    project's when its weights ship and its card meets ``DETECTOR_BAR``, else the cascade."""
    if which not in DETECTORS:
        raise BadInput(f"--detector {which!r}: unknown; known: {', '.join(DETECTORS)}")
    det = project_detector() if which != "haar" else None
    why = "no shipped weights for task detector yet" if det is None else project_detector_shortfall()
    if det is not None and (which == "project" or why is None):
        return det, 1.8, "blendbench detector"
    if which == "project":
        raise BadInput("--detector project: task detector is not registered with shipped weights here")
    return haar_detector(), HAAR_MARGIN, "opencv-haar-frontalface" + ("" if which == "haar" else f" ({why})")


# "auto" takes the project's detector only once its card shows it at the bar on held-out pictures
# (composed group photos of test-split heads, the card's "pictures" test row, at the threshold detect_faces uses).
# The per-128-px-view figures are not the bar: a quarter of those faces are 7-12 px boxes no video frame has.
# On the 11 video test sequences (torch fp32) the project's detector tracked 100 % of face frames, Haar 99.6 %,
# same MNE (1.898 vs 1.899 %); a face that left the frame was found again at frame 73 (Haar: 77), then lost and
# found again once more on frame 79 (research/video_demo.py; README, "Video").
DETECTOR_BAR = {"recall": 0.95, "precision": 0.95}


def project_detector_shortfall() -> str | None:
    """Why the shipped detector is not good enough for "auto" (its card's held-out picture recall / precision
    below ``DETECTOR_BAR``), or None when it is."""
    import json
    from models.detector.task import WEIGHTS_DIR
    card = WEIGHTS_DIR / "detector.json"
    try:
        test = json.loads(card.read_text())["pictures"]["test"]
        worst = {k: float(test[k]) for k in DETECTOR_BAR}
    except (OSError, ValueError, KeyError, TypeError):
        return f"{card.name}: no held-out picture metrics"
    if all(worst[k] >= bar for k, bar in DETECTOR_BAR.items()):
        return None
    return "shipped detector below its bar: " + ", ".join(f"{k} {worst[k]:.2f} < {bar}" for k, bar in DETECTOR_BAR.items()
                                                          if worst[k] < bar)


# ---- tracking -----------------------------------------------------------------------------------
@dataclass
class FrameResult:
    index: int
    face: bool
    source: str                               # "detected" / "tracked" / "none"
    lost: bool = False                        # tracking was lost on this frame (then re-detected or not)
    track: int = -1                           # id of the face track (a new one after each detection)
    landmarks: np.ndarray | None = None       # (478, 3) filtered, image pixels
    raw_landmarks: np.ndarray | None = None   # (478, 3) unfiltered
    scores: np.ndarray | None = None          # (52,) filtered (and calibrated)
    raw_scores: np.ndarray | None = None      # (52,) unfiltered
    rotation: np.ndarray | None = None        # (3, 3)
    box: tuple | None = None
    ms: dict = field(default_factory=dict)

    def to_json(self, names, fps: float) -> dict:
        doc = {"frame": self.index, "time_s": round(self.index / fps, 4), "face": self.face, "source": self.source}
        if self.lost:
            doc["lost"] = True
        if self.face:
            doc["track"] = self.track
            if self.box is not None:
                doc["box"] = [round(float(v), 1) for v in self.box]
            doc["landmarks"] = np.round(self.landmarks, 3).tolist()
            doc["blendshapes"] = {n: round(float(v), 6) for n, v in zip(names, self.scores)}
            doc["rotation"] = np.round(self.rotation, 6).tolist()
        doc["ms"] = {k: round(v, 3) for k, v in self.ms.items()}
        return doc


def iod_px(lm: np.ndarray) -> float:
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER
    return float(np.linalg.norm(lm[LEFT_EYE_OUTER, :2] - lm[RIGHT_EYE_OUTER, :2]))


class VideoTracker:
    """One face across the frames of a stream (see the module docstring). ``landmark_stage`` and
    ``blendshape_stage`` are ``harness.pipeline.Stage``s; ``detector`` a :data:`Detector` with its crop margin;
    ``mirror``: each landmark pass averaged with its mirror image's (``models.landmarks.mirror``); ``definition``: the
    adapter from another landmark model's placement to ours (``harness.pipeline.definition``)."""

    def __init__(self, landmark_stage, blendshape_stage, detector: Detector, margin: float = HAAR_MARGIN,
                 filter_cfg=None, fps: float = DEFAULT_FPS, calibration=None, mirror: bool = False, definition=None):
        from harness.video.filters import DEFAULTS, make_filters
        from models.face.topology import blendshape_names, subset146
        self.lm_stage, self.bs_stage = landmark_stage, blendshape_stage
        self.detector, self.margin = detector, margin
        self.filter_cfg = filter_cfg or DEFAULTS
        self.fl, self.fc = make_filters(self.filter_cfg, fps)
        self.calibration, self.mirror = calibration, mirror
        self.definition = definition        # a models.blendshapes.definition.DefinitionAdapter (foreign landmarks)
        self.sub, self.names = subset146(), blendshape_names()
        self.prev: np.ndarray | None = None
        self.prev_crop = None                   # the tracked crop ``prev`` defines (made once, used twice)
        self.thumb: np.ndarray | None = None
        self.last_ncc = 1.0
        self.tracks, self.index = 0, 0

    def _landmarks(self, img, crop, x=None) -> np.ndarray:
        from harness.pipeline import crop_input
        from harness.pipeline.stage import landmark_pass
        return crop.to_image(landmark_pass(self.lm_stage, crop_input(img, crop) if x is None else x, self.mirror))

    def _still_there(self, img, lm, x, ms) -> bool:
        """The appearance check (module docstring): False when the crop changed and no face box holds ``lm``."""
        thumb = _thumbnail(x)
        ncc = float(np.mean(thumb * self.thumb)) if self.thumb is not None else 1.0
        self.thumb = thumb
        self.last_ncc = ncc
        if ncc >= MIN_NCC:
            return True
        t0 = time.perf_counter()
        found = self.detector(img)
        ms["verify"] = (time.perf_counter() - t0) * 1e3
        cx, cy = lm[:, :2].mean(0)
        return any(b[0] <= cx <= b[2] and b[1] <= cy <= b[3] for b, _ in found)

    def _detect(self, img, ms) -> tuple[np.ndarray, tuple] | None:
        from harness.pipeline import Crop, TrackedCrop
        t0 = time.perf_counter()
        found = self.detector(img)
        ms["detect"] = (time.perf_counter() - t0) * 1e3
        if not found:
            return None
        box = found[0][0]
        lm = self._landmarks(img, Crop.from_box(box, self.margin))
        try:
            lm = self._landmarks(img, TrackedCrop.from_landmarks(lm))
        except ValueError:
            return None
        return lm, box

    def _plausible(self, lm: np.ndarray, img: np.ndarray) -> bool:
        if not np.isfinite(lm).all():
            return False
        h, w = img.shape[:2]
        inside = ((lm[:, 0] >= 0) & (lm[:, 0] < w) & (lm[:, 1] >= 0) & (lm[:, 1] < h)).mean()
        if inside < MIN_INSIDE or iod_px(lm) < MIN_IOD_PX:
            return False
        if self.prev is not None:
            a, b = iod_px(lm), iod_px(self.prev)
            if not (b / MAX_SCALE_JUMP < a < b * MAX_SCALE_JUMP):
                return False
        return True

    def __call__(self, img: np.ndarray) -> FrameResult:
        from harness.pipeline import TrackedCrop, check_image, crop_input, upright_points
        from harness.pipeline.face import rotation_6d_numpy
        img = check_image(img)
        i, self.index = self.index, self.index + 1
        ms: dict[str, float] = {}
        t0 = time.perf_counter()
        source, lost, box, lm = "tracked", False, None, None
        if self.prev is not None:
            try:
                crop = self.prev_crop or TrackedCrop.from_landmarks(self.prev)
                x = crop_input(img, crop)
                lm = self._landmarks(img, crop, x)
            except ValueError:
                lm = None
            ms["landmarks"] = (time.perf_counter() - t0) * 1e3
            if lm is None or not self._plausible(lm, img) or not self._still_there(img, lm, x, ms):
                lost, lm, self.prev, self.prev_crop, self.thumb = True, None, None, None, None
        if lm is None:
            got = self._detect(img, ms)
            ms["landmarks_detect"] = (time.perf_counter() - t0) * 1e3 - ms.get("landmarks", 0.0) - ms["detect"]
            if got is None or not self._plausible(got[0], img):
                ms["total"] = (time.perf_counter() - t0) * 1e3
                return FrameResult(i, False, "none", lost, ms=ms)
            lm, box = got
            source = "detected"
            self.thumb = _thumbnail(crop_input(img, TrackedCrop.from_landmarks(lm)))
            self.tracks += 1
            self.fl.reset()
            self.fc.reset()
        t1 = time.perf_counter()
        crop = TrackedCrop.from_landmarks(lm)
        self.prev, self.prev_crop = lm, crop
        pts = upright_points(lm[self.sub], crop)
        coef, r6 = self.bs_stage(pts if self.definition is None else self.definition(pts))
        raw = np.clip(np.asarray(coef, np.float64).reshape(-1), 0.0, 1.0)
        rot = rotation_6d_numpy(r6)
        t2 = time.perf_counter()
        ms["blendshapes"] = (t2 - t1) * 1e3
        lm_f = self.fl(lm, max(iod_px(lm), 1e-3))
        scores = self.fc(raw)
        if self.calibration is not None:
            self.calibration.observe(scores)
            scores = self.calibration(scores)
        t3 = time.perf_counter()
        ms.update(filter=(t3 - t2) * 1e3, total=(t3 - t0) * 1e3)
        return FrameResult(i, True, source, lost, self.tracks, lm_f, lm, np.clip(scores, 0, 1), raw, rot, box, ms)


def _thumbnail(x: np.ndarray) -> np.ndarray:
    """32 x 32 grey thumbnail of a [1, 256, 256, 3] crop input, zero mean and unit variance."""
    import cv2
    g = cv2.resize(x[0], (32, 32), interpolation=cv2.INTER_AREA).mean(-1).ravel()
    return (g - g.mean()) / max(float(g.std()), 1e-6)


def measure_filter_ms(n: int = 300, seed: int = 0) -> dict:
    """p90 / p50 of what the video loop adds per tracked frame to the full pipeline's work: the default filter on
    478 landmarks and 52 scores, and the appearance check's thumbnail correlation (the video budget's extra)."""
    from harness.video.filters import DEFAULTS, make_filters
    rng = np.random.default_rng(seed)
    fl, fc = make_filters(DEFAULTS, DEFAULT_FPS)
    lm, sc = rng.uniform(0, 256, (478, 3)), rng.uniform(0, 1, 52)
    x = rng.uniform(0, 1, (1, 256, 256, 3)).astype(np.float32)
    prev = _thumbnail(x)
    times = np.empty(n)
    for i in range(n + 20):
        t0 = time.perf_counter()
        fl(lm + rng.normal(0, 0.3, lm.shape), 70.0)
        fc(sc)
        float(np.mean(_thumbnail(x) * prev))
        if i >= 20:
            times[i - 20] = (time.perf_counter() - t0) * 1e3
    return {"p90_ms": float(np.percentile(times, 90)), "p50_ms": float(np.median(times)), "n": n}
