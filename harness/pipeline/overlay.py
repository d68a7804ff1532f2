"""Overlay drawing: the landmarks and the crop on the image, written as PNG."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models.errors import BadInput


def overlay(img: np.ndarray, landmarks: np.ndarray, crop=None, max_side: int = 768) -> np.ndarray:
    """RGB uint8 picture of ``img`` with the 478 landmarks (iris and eye/lip points highlighted) and the crop."""
    import cv2
    from models.face.topology import LEFT_IRIS, RIGHT_IRIS, regions478
    h, w = img.shape[:2]
    k = min(1.0, max_side / max(h, w)) if max(h, w) > max_side else max(1.0, 384 / max(h, w))
    out = cv2.resize(img, (int(round(w * k)), int(round(h * k))), interpolation=cv2.INTER_AREA if k < 1
                     else cv2.INTER_LINEAR)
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
    return out


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    import cv2
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), np.ascontiguousarray(rgb[..., ::-1])):
        raise BadInput(f"{p}: cannot write the overlay picture")
    return p
