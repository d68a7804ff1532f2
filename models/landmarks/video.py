"""Frames of a synthetic sequence (``models.face.sequences``): rendered, with a camera's sensor noise.

One look per sequence (skin, iris, light, background: ``appearance.sample_appearance``
seeded by the sequence), the head rendered per frame at the truth's pose and
expression, then per-frame Gaussian sensor noise (``NOISE_SIGMA`` grey levels)
and a fixed slight blur: the only thing that changes between the frames of a
still sequence is the noise and the tiny sway. The rendered 478 landmarks are
exactly the sequence's ``landmarks478``. Video files go through OpenCV's FFmpeg
writer (mp4v); a frames folder is numbered PNGs.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from models.errors import BadInput
from models.face.sequences import SPLIT_BASE, Sequence

NOISE_SIGMA = 3.0        # grey levels, per frame
BLUR_SIGMA = 0.6
LOOK_STREAM = 11

_RENDERERS: dict = {}


def video_renderer(camera):
    """One renderer (EGL context) per camera size in this process."""
    key = (camera.size, camera.focal)
    if key not in _RENDERERS:
        from models.landmarks.renderer import Renderer
        _RENDERERS[key] = Renderer(camera)
    return _RENDERERS[key]


def render_sequence(seq: Sequence, noise_sigma: float = NOISE_SIGMA, progress=None) -> np.ndarray:
    """(T, H, W, 3) uint8 RGB frames of ``seq``. ``progress(i)`` is called after each frame."""
    import torch

    from models.landmarks.appearance import sample_appearance
    r = video_renderer(seq.camera)
    rng = np.random.default_rng([seq.seed, LOOK_STREAM, SPLIT_BASE[seq.split]])
    look = sample_appearance(r.mesh, rng, seq.camera.size)
    ident = torch.from_numpy(seq.identity)
    out = np.empty((len(seq), seq.camera.size, seq.camera.size, 3), np.uint8)
    for i in range(len(seq)):
        img = r.render(ident, torch.from_numpy(seq.geometry_coeffs[i]), torch.from_numpy(seq.rotation[i]),
                       torch.from_numpy(seq.translation[i]), look).astype(np.float32)
        img = cv2.GaussianBlur(img, (0, 0), BLUR_SIGMA)
        img += rng.normal(0, noise_sigma, img.shape).astype(np.float32)
        out[i] = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        if progress:
            progress(i)
    return out


def write_mp4(frames: np.ndarray, path: str | Path, fps: float) -> Path:
    """(T, H, W, 3) RGB uint8 -> an mp4 (MPEG-4 part 2, OpenCV's FFmpeg backend)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not vw.isOpened():
        raise BadInput(f"{p}: OpenCV cannot write an mp4 here (no FFmpeg video writer)")
    for f in frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))
    vw.release()
    return p


def write_frames_dir(frames: np.ndarray, path: str | Path) -> Path:
    """Numbered PNGs ``000000.png`` ... in ``path``."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        if not cv2.imwrite(str(p / f"{i:06d}.png"), np.ascontiguousarray(f[..., ::-1])):
            raise BadInput(f"{p}: cannot write frame {i}")
    return p
