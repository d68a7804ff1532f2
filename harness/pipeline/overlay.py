"""Overlay drawing: the landmarks, the crop and the detector's box on the image, written as PNG."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models.errors import BadInput


def _canvas(img: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    import cv2
    h, w = img.shape[:2]
    k = min(1.0, max_side / max(h, w)) if max(h, w) > max_side else max(1.0, 384 / max(h, w))
    out = cv2.resize(img, (int(round(w * k)), int(round(h * k))), interpolation=cv2.INTER_AREA if k < 1
                     else cv2.INTER_LINEAR)
    return out, k


def _draw(out: np.ndarray, k: float, landmarks: np.ndarray, crop=None, box=None, label: str | None = None) -> None:
    import cv2
    from models.face.topology import LEFT_IRIS, RIGHT_IRIS, regions478
    r = regions478()
    special = set(r.lips.tolist()) | set(r.eyes.tolist())
    iris = set(LEFT_IRIS) | set(RIGHT_IRIS)
    rad = max(1, int(round(out.shape[1] / 300)))
    for i, (x, y, _) in enumerate(np.asarray(landmarks)):
        col = (255, 60, 60) if i in iris else (255, 220, 0) if i in special else (0, 255, 0)
        cv2.circle(out, (int(round(x * k)), int(round(y * k))), rad, col, -1, lineType=cv2.LINE_AA)
    if crop is not None:
        poly = np.round(crop.corners() * k).astype(np.int32)
        cv2.polylines(out, [poly], True, (80, 160, 255), 1, lineType=cv2.LINE_AA)
    if box is not None:
        x0, y0, x1, y1 = (int(round(v * k)) for v in box)
        cv2.rectangle(out, (x0, y0), (x1, y1), (255, 0, 255), 1, lineType=cv2.LINE_AA)
        if label:
            cv2.putText(out, label, (x0, max(10, y0 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 0, 255), 1,
                        cv2.LINE_AA)


def overlay(img: np.ndarray, landmarks: np.ndarray, crop=None, max_side: int = 768) -> np.ndarray:
    """RGB uint8 picture of ``img`` with the 478 landmarks (iris and eye/lip points highlighted) and the crop."""
    out, k = _canvas(img, max_side)
    _draw(out, k, landmarks, crop)
    return out


def overlay_faces(img: np.ndarray, faces, max_side: int = 1024) -> np.ndarray:
    """RGB uint8 picture with every face of ``faces`` (pipeline Results): landmarks, crop, box and score."""
    out, k = _canvas(img, max_side)
    for f in faces:
        _draw(out, k, f.landmarks, f.crop, f.box, None if f.score is None else f"{f.score:.2f}")
    return out


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    import cv2
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), np.ascontiguousarray(rgb[..., ::-1])):
        raise BadInput(f"{p}: cannot write the overlay picture")
    return p
