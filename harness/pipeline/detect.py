"""The face-detector stage: a registered detector (torch) or an exported file on a harness backend, as the
``run`` that :func:`models.detector.detect.detect_faces` feeds its views to (one view per call: exported
files take a batch of one). ``mediapipe`` is the packaged fallback: MediaPipe's BlazeFace (short range,
``face_detector.tflite`` of the Face Landmarker bundle, Apache-2.0; ``harness.imports.baselines.detector_path``),
its input mapped from [0, 1] to its [-1, 1] and its boxes re-encoded as our anchors' offsets, in our box
convention (its boxes are tighter: x ``MP_BOX_SCALE`` about a centre ``MP_BOX_RAISE`` of the side higher,
as measured against its own landmark model's extents on the package photos)."""
from __future__ import annotations

import numpy as np

from harness.pipeline.stage import Stage

MP_BOX_SCALE = 1.2
MP_BOX_RAISE = 0.05
# MediaPipe's score threshold: the lowest at which precision is >= 0.95 on the validation group photos with the
# fine tile levels (research/detector_photos.py --split val: 0.75 -> recall 0.878, precision 0.973), the rule the
# project detector's card threshold follows on its own validation pool
MP_THRESHOLD = 0.75


class DetectorStage:
    def __init__(self, ref: str = "detector", backend: str | None = None, threads: int = 1):
        inputs, outputs = ["image"], ["regressors", "classificators"]      # models.detector.task INPUTS / OUTPUTS
        self.mediapipe = ref == "mediapipe"
        if self.mediapipe:
            from harness.imports.baselines import detector_path
            ref = str(detector_path())
        self.stage = Stage(ref, backend, threads, inputs=inputs, outputs=outputs)
        self.kind = "mediapipe:" + self.stage.kind if self.mediapipe else self.stage.kind

    def run(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, np.float32)
        outs = [self.stage((v * 2.0 - 1.0 if self.mediapipe else v)[None]) for v in x]
        reg = np.concatenate([np.asarray(o[0]).reshape(1, 896, -1) for o in outs])
        cls = np.concatenate([np.asarray(o[1]).reshape(1, 896, 1) for o in outs])
        return (mediapipe_to_offsets(reg) if self.mediapipe else reg), cls

    def __call__(self, img: np.ndarray, max_faces: int = 1, threshold: float | None = None, levels=None,
                 search: dict | None = None):
        """``search``: filled with what was searched (``models.detector.detect``: views, tiled, why)."""
        from models.detector.detect import detect_faces, picture_levels, shipped_picture_threshold
        default = MP_THRESHOLD if self.mediapipe else shipped_picture_threshold()
        return detect_faces(img, max_faces, self.run, default if threshold is None else threshold,
                            levels=levels or picture_levels(*np.asarray(img).shape[:2]), search=search)


    def frame_detector(self):
        """This stage as the video loop's ``Detector`` (``harness.video.loop``): frame -> [(box, score)], best first."""
        return lambda frame: [(d.box, d.score) for d in self(frame, 1)]


def mediapipe_to_offsets(reg: np.ndarray) -> np.ndarray:
    """(N, 896, 16) MediaPipe regressors (centre / size in 128-px units of fixed-size anchors, 6 keypoints)
    -> (N, 896, 4) offsets of our anchors (``models.detector.anchors.encode``) of the box in our convention."""
    from models.detector.anchors import SIZE, VARIANCE, anchors
    a = anchors()
    c = a[:, :2] + reg[..., :2] / SIZE
    wh = np.maximum(reg[..., 2:4] / SIZE, 1e-4) * MP_BOX_SCALE
    c = c - np.stack([np.zeros_like(wh[..., 1]), MP_BOX_RAISE * wh[..., 1] / MP_BOX_SCALE], -1)
    return (np.concatenate([(c - a[:, :2]) / a[:, 2:], np.log(wh / a[:, 2:])], -1) * VARIANCE).astype(np.float32)

