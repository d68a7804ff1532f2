"""The pipeline itself: image -> crop -> landmark stage -> 146 subset -> blendshape stage -> 52 scores +
head rotation (``harness.pipeline`` describes the whole)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from harness.pipeline.crop import Crop, TrackedCrop, crop_for, crop_input, upright_points
from harness.pipeline.image import check_image
from harness.pipeline.stage import Stage, landmark_pass
from models.errors import BadInput


def rotation_6d_numpy(r6) -> np.ndarray:
    """(3, 3) float64 rotation of a 6D output, Gram-Schmidt as ``models.blendshapes.mixer.rotation_from_6d``
    (columns a1, a2, a1 x a2), on plain floats: no torch (its import alone is seconds of a CLI call's start), and
    a video frame cannot spare numpy's per-call cost on 3-vectors."""
    x1, y1, z1, x2, y2, z2 = (float(v) for v in np.asarray(r6, np.float32).reshape(6))
    n1 = max(math.sqrt(x1 * x1 + y1 * y1 + z1 * z1), 1e-12)
    x1, y1, z1 = x1 / n1, y1 / n1, z1 / n1
    dot = x1 * x2 + y1 * y2 + z1 * z2
    x2, y2, z2 = x2 - dot * x1, y2 - dot * y1, z2 - dot * z1
    n2 = max(math.sqrt(x2 * x2 + y2 * y2 + z2 * z2), 1e-12)
    x2, y2, z2 = x2 / n2, y2 / n2, z2 / n2
    x3, y3, z3 = y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2
    return np.array([[x1, x2, x3], [y1, y2, y3], [z1, z2, z3]])


def task_io(model: str) -> tuple[list[str], list[str]]:
    """The registered model's input and output names: what a stage of its task is fed and returns."""
    from models.registry import get_model
    spec = get_model(model)
    return [t.name for t in spec.inputs], [t.name for t in spec.outputs]


@dataclass
class Result:
    landmarks: np.ndarray                 # (478, 3) image pixels
    blendshapes: dict[str, float]         # 52 names -> score in [0, 1]
    rotation: np.ndarray                  # (3, 3) camera-from-head
    crop: "Crop | TrackedCrop"
    crop_landmarks: np.ndarray            # (478, 3) crop pixels
    ms: dict[str, float] = field(default_factory=dict)
    passes: int = 1                       # landmark passes behind the result (2: on the tracked crop)
    box: tuple | None = None              # the face box the first crop was made from (detector's or --box)
    score: float | None = None            # the detector's score (None: a given box or the centred crop)
    mirror: bool = False                  # the result's landmark pass averaged with its mirror image's

    def to_json(self) -> dict:
        return {"box": None if self.box is None else [round(float(v), 2) for v in self.box],
                "score": None if self.score is None else round(float(self.score), 4),
                "landmarks": np.round(self.landmarks, 3).tolist(),
                "blendshapes": {k: round(float(v), 6) for k, v in self.blendshapes.items()},
                "rotation": np.round(self.rotation, 6).tolist(), "landmark_passes": self.passes,
                "mirror": self.mirror}

    def top(self, k: int = 8) -> list[tuple[str, float]]:
        items = [(n, s) for n, s in self.blendshapes.items() if n != "_neutral"]
        return sorted(items, key=lambda t: -t[1])[:k]


class Pipeline:
    """``passes=2`` (default, a still image): the box crop's landmarks define a tracked crop (eyes level,
    face centred and scaled, ``models.landmarks.tracking``) and a second landmark pass on it gives the result, as
    MediaPipe's tracker feeds its mesh model; in a video the previous frame's landmarks would make that
    crop, so a frame costs one landmark pass. ``passes=1``: the box crop only. If the first pass gives
    landmarks no crop can be made from, the first pass is the result (``Result.passes`` says which).
    ``mirror`` (default): the result's pass is the mean of the crop's landmarks and its mirror image's, twice that
    pass's time for a lower error (validation renders: plain 2.69 -> 2.58 %, all realism factors 4.56 -> 4.22, wide
    poses 4.80 -> 4.60). With two passes the first, which only places the tracked crop, runs once: 3 landmark
    runs a picture, box crops of validation renders 2.554 -> 2.572 % against both passes mirrored (the rule of
    ``research/picture_passes.py``, written before its figures)."""

    def __init__(self, landmarks: str = "landmarks", blendshapes: str = "blendshapes", backend: str | None = None,
                 threads: int = 1, box=None, margin: float = 1.8, passes: int = 2, detector: str | None = None,
                 mirror: bool = True, io: dict | None = None):
        from models.face.topology import blendshape_names, subset146
        if passes not in (1, 2):
            raise BadInput(f"--passes {passes}: must be 1 (box crop) or 2 (box crop, then tracked crop)")
        io = io or {}               # {task: (inputs, outputs)}: a shipped file's manifest has them (no registry)
        (lm_in, lm_out), (bs_in, bs_out) = (io.get(t) or task_io(t) for t in ("landmarks", "blendshapes"))
        self.landmark_stage = Stage(landmarks, backend, threads, inputs=lm_in, outputs=lm_out, task="landmarks")
        self.blendshape_stage = Stage(blendshapes, backend, threads, inputs=bs_in, outputs=bs_out, task="blendshapes")
        self.box, self.margin, self.passes, self.mirror = box, margin, passes, mirror
        self.sub, self.names = subset146(), blendshape_names()
        self.definition = None          # a models.blendshapes.definition.DefinitionAdapter (harness.pipeline.definition)
        self.detector_stage = None
        self.search: dict = {}      # what the detector searched on the last picture (models.detector.detect)
        if detector is not None and box is None:
            from harness.pipeline.detect import DetectorStage
            self.detector_stage = DetectorStage(detector, backend, threads)

    @property
    def foreign_landmarks(self) -> bool:
        """The landmark stage is another model's file (run through an import adapter) and the blendshape stage is
        ours: each landmark model places the points its own way, and ours reads our placement."""
        return self.landmark_stage.adapter is not None and self.blendshape_stage.adapter is None

    @property
    def definition_note(self) -> str | None:
        """A warning when ``foreign_landmarks`` and no definition adapter maps their points into ours."""
        if not self.foreign_landmarks or self.definition is not None:
            return None
        return (f"note: {self.landmark_stage.kind} places the landmarks its own way and the blendshape model reads "
                f"ours: behind MediaPipe's landmark model it agreed with MediaPipe's pipeline at r = 0.24 on photos "
                f"(ours -> ours 0.74; with --definition-adapter auto 0.64; README, 'The whole pipeline on the photos')")

    def crop_for(self, img: np.ndarray, box=None) -> Crop:
        return crop_for(img, self.box if box is None else box, self.margin)

    def faces(self, img: np.ndarray, max_faces: int = 1) -> list[Result]:
        """One Result per face, best first: the detector's faces (up to ``max_faces``; none found, an empty
        list), or the given box / centred crop when the pipeline has no detector. ``ms["detect"]`` on the first."""
        img = check_image(img)
        if self.detector_stage is None:
            return [self(img)]
        t0 = time.perf_counter()
        self.search = {}
        found = self.detector_stage(img, max_faces, search=self.search)
        ms = (time.perf_counter() - t0) * 1e3
        out = [self(img, box=d.box, score=d.score) for d in found]
        if out:
            out[0].ms["detect"] = ms
        return out

    def _landmarks(self, img: np.ndarray, crop, mirror: bool) -> np.ndarray:
        return landmark_pass(self.landmark_stage, crop_input(img, crop), mirror)

    def __call__(self, img: np.ndarray, box=None, score: float | None = None) -> Result:
        t0 = time.perf_counter()
        img = check_image(img)
        crop = self.crop_for(img, box)
        mirrored = self.mirror and self.passes == 1     # a first pass that places the tracked crop runs once
        lm = self._landmarks(img, crop, mirrored)
        t1 = time.perf_counter()
        ms = {"landmarks": (t1 - t0) * 1e3}
        passes = 1
        if self.passes == 2:
            try:
                tracked = TrackedCrop.from_landmarks(crop.to_image(lm))
            except ValueError:
                tracked = None
            if tracked is not None:
                crop, lm, passes, mirrored = tracked, self._landmarks(img, tracked, self.mirror), 2, self.mirror
                ms["landmarks_tracked"] = (time.perf_counter() - t1) * 1e3
        t2 = time.perf_counter()
        lm_image = crop.to_image(lm)
        pts = upright_points(lm_image[self.sub], crop)
        if self.definition is not None:
            pts = self.definition(pts)
        coef, r6 = self.blendshape_stage(pts)
        t3 = time.perf_counter()
        scores = np.clip(np.asarray(coef, np.float64).reshape(-1), 0.0, 1.0)
        rot = rotation_6d_numpy(r6)
        named = dict(zip(self.names, scores.tolist()))
        t4 = time.perf_counter()
        ms.update(blendshapes=(t3 - t2) * 1e3, post=(t4 - t3) * 1e3, total=(t4 - t0) * 1e3)
        given = box if box is not None else self.box
        return Result(lm_image, named, rot.astype(np.float64), crop, lm, ms, passes,
                      None if given is None else tuple(float(v) for v in given), score, mirrored)
