"""The face-detector stage: a registered detector (torch) or an exported file on a harness backend, as the
``run`` that :func:`models.detector.detect.detect_faces` feeds its views to (one view per call: exported
files take a batch of one)."""
from __future__ import annotations

import numpy as np

from harness.pipeline.stage import Stage


class DetectorStage:
    def __init__(self, ref: str = "detector", backend: str | None = None, threads: int = 1):
        from harness.pipeline.face import task_io
        inputs, outputs = task_io("detector")
        self.stage = Stage(ref, backend, threads, inputs=inputs, outputs=outputs)
        self.kind = self.stage.kind

    def run(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        outs = [self.stage(v[None]) for v in np.asarray(x, np.float32)]
        return (np.concatenate([np.asarray(o[0]).reshape(1, 896, 4) for o in outs]),
                np.concatenate([np.asarray(o[1]).reshape(1, 896, 1) for o in outs]))

    def __call__(self, img: np.ndarray, max_faces: int = 1, threshold: float | None = None):
        from models.detector.detect import detect_faces
        from models.detector.task import THRESHOLD
        return detect_faces(img, max_faces, self.run, THRESHOLD if threshold is None else threshold)
