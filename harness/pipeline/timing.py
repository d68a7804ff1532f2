"""Per-frame timing: the app-side work around the models, what ``harness.timing.budget`` adds to a pipeline's
stage latencies."""
from __future__ import annotations

import time

import numpy as np

from harness.pipeline.crop import CROP, TrackedCrop, crop_input, upright_points

RUNS = {"landmarks": 500, "image": 300}        # timed runs per start (after 20 warm-up runs)


def measure_pre_post_ms(start: str = "image", n: int | None = None, seed: int = 0,
                        frame: tuple[int, int] = (640, 480), face_iod_px: float = 120.0) -> dict:
    """p90 / p50 of one frame's app-side work, without the models. Returns ``{"p90_ms", "p50_ms", "n"}``
    (plus ``"frame"`` for ``start="image"``).

    ``start="landmarks"``, the blendshape model alone: pre, 478 face-mesh landmarks -> the 146-subset's
    (x, y) as a contiguous [1, 146, 2] float32 array; post, the 52 scores -> {name: score}, the 6D rotation
    -> a 3x3 matrix.

    ``start="image"``, the full pipeline per video frame: the tracked crop from the previous frame's
    landmarks and its warp of a ``frame``-sized RGB image to the [1, 256, 256, 3] float input, landmarks
    back to the image, the 146 subset, scores -> names and the 6D rotation -> 3x3. The "full" pipeline
    counts one landmark pass per frame (a still image's first, box-crop pass is not a frame's cost). The
    previous frame's face is MediaPipe's canonical mesh, frontal, centred, with ``face_iod_px`` between the
    outer eye corners (120 px: a front camera at arm's length; its tracked crop is ~440 px, so the warp
    area-averages first, as most frames do).
    """
    if start not in RUNS:
        raise ValueError(f"start {start!r}: one of {', '.join(RUNS)}")
    n = RUNS[start] if n is None else n
    rng = np.random.default_rng(seed)
    work, check = _from_landmarks(rng) if start == "landmarks" else _from_image(rng, frame, face_iod_px)
    times = np.empty(n)
    for i in range(n + 20):
        t0 = time.perf_counter()
        last = work()
        dt = time.perf_counter() - t0
        if i >= 20:
            times[i - 20] = dt * 1e3
    check(*last)
    out = {"p90_ms": float(np.percentile(times, 90)), "p50_ms": float(np.median(times)), "n": n}
    return out if start == "landmarks" else {**out, "frame": list(frame)}


def _from_landmarks(rng):
    import torch

    from models.blendshapes.mixer import rotation_from_6d
    from models.face.topology import N_MESH, blendshape_names, subset146

    idx, names = subset146(), blendshape_names()
    mesh = rng.uniform(0, 256, size=(N_MESH, 3)).astype(np.float32)
    scores = rng.uniform(0, 1, size=(1, len(names))).astype(np.float32)
    r6 = rng.normal(size=(1, 6)).astype(np.float32)

    def work():
        x = np.ascontiguousarray(mesh[idx, :2][None], dtype=np.float32)
        named = dict(zip(names, scores[0].tolist()))
        rot = rotation_from_6d(torch.from_numpy(r6)).numpy()
        return x, named, rot

    def check(x, named, rot):
        assert x.shape == (1, 146, 2) and len(named) == len(names) and rot.shape == (1, 3, 3)
    return work, check


def _from_image(rng, frame, face_iod_px):
    import torch

    from models.blendshapes.mixer import rotation_from_6d
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, blendshape_names, canonical_mesh, subset146

    img = rng.integers(0, 256, (frame[1], frame[0], 3), dtype=np.uint8)
    lm = rng.uniform(0, CROP, (478, 3)).astype(np.float32)
    v = canonical_mesh()[0].astype(np.float64)
    k = face_iod_px / np.linalg.norm(v[LEFT_EYE_OUTER, :2] - v[RIGHT_EYE_OUTER, :2])
    prev = np.stack([frame[0] / 2 + k * v[:, 0], frame[1] / 2 - k * v[:, 1], k * v[:, 2]], 1)
    scores, r6 = rng.uniform(0, 1, 52), rng.normal(size=(1, 6)).astype(np.float32)
    sub, names = subset146(), blendshape_names()

    def work():
        crop = TrackedCrop.from_landmarks(prev)
        x = crop_input(img, crop)
        back = crop.to_image(lm)
        pts = upright_points(back[sub], crop)
        named = dict(zip(names, np.clip(scores, 0, 1).tolist()))
        rot = rotation_from_6d(torch.from_numpy(r6)).numpy()
        return x, back, pts, named, rot

    def check(x, back, pts, named, rot):
        assert x.shape == (1, CROP, CROP, 3) and pts.shape == (1, 146, 2) and len(named) == 52
        assert rot.shape == (1, 3, 3) and back.shape == (478, 3)
    return work, check
