"""Synthetic video: seeded 30 FPS sequences of one held-out identity with the truth of every frame.

A sequence is a trajectory of the data engine's inputs (52 coefficients, head
rotation and translation) for one identity, projected per frame by the same
camera model (``DataEngine.project``) into a larger frame than the training
crop (``VIDEO_CAMERA``: 384 x 384 px, the face's inter-ocular distance 60-80
px). Kinds (``KINDS``):

- ``still``: a constant near-neutral expression; the head only sways (0.3 deg,
  0.3 px, slow sines), so any frame-to-frame motion beyond the truth's is jitter;
- ``smooth``: expression keyframes from the blendshape prior every 0.8 s and a
  wandering head (yaw +-20, pitch +-12, roll +-8 deg, +-20 px), eased between;
- ``blink``: a near-neutral face blinking three times (close in 2 frames,
  1 frame shut, open in 3: a 200 ms blink);
- ``mouth_step``: jawOpen 0 -> 0.7 in one frame (a step), held 1 s, then a
  0.5 s ramp back to 0;
- ``turn_step``: a quick head turn, yaw 0 -> 30 deg in 3 frames (100 ms), held,
  and back;
- ``leave``: the face slides out of the frame to the right, stays out, and
  comes back (for re-detection);
- ``calib``: rest, a blink, a smile, a jaw opening, rest (the neutral
  calibration's figures).

``rest_offset`` ({name: r}) gives the identity a resting face that is not the
model's neutral: the geometry's coefficient is ``r + (1 - r) c`` where ``c`` is
the truth (the user's expression relative to their own rest), so a user with
r = 0.2 on eyeBlinkLeft rests with that eye narrowed and still closes it fully.
Seeds: ``split`` "val" and "test" draw from disjoint ranges clear of the
training stream and the other held-out sets.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from models.face.data_engine import HELDOUT_SEED_OFFSET, IOD_CM, CameraConfig, DataEngine, euler_to_matrix
from models.face.topology import blendshape_names

FPS = 30.0
VIDEO_CAMERA = CameraConfig(size=384, focal=900.0)
VIDEO_SEED_OFFSET = 5 * HELDOUT_SEED_OFFSET
SPLIT_BASE = {"val": 0, "test": 500_000}
KINDS = ("still", "smooth", "blink", "mouth_step", "turn_step", "leave", "calib")
FRAMES = {"still": 90, "smooth": 120, "blink": 90, "mouth_step": 90, "turn_step": 90, "leave": 120, "calib": 150}
# where the lag is measured: (event, first frame, end frame, coefficient or None); the landmarks' lag is
# always measured too, on their progress along the truth's own motion from the first to the last frame
EVENTS = {"mouth_step": (("jaw step", 20, 50, "jawOpen"), ("jaw ramp", 50, 85, "jawOpen")),
          "turn_step": (("head turn", 20, 50, None), ("head turn back", 50, 85, None))}
MOVING = ("smooth", "blink", "mouth_step", "turn_step")
REST_OFFSET_RANGES = {"jawOpen": (0.08, 0.15), "mouthFunnel": (0.05, 0.12), "mouthPucker": (0.05, 0.12),
                      "eyeBlinkLeft": (0.15, 0.3), "eyeBlinkRight": (0.15, 0.3)}


@dataclass
class Sequence:
    kind: str
    seed: int
    split: str
    coeffs: np.ndarray            # (T, 52) truth, relative to the user's rest
    geometry_coeffs: np.ndarray   # (T, 52) what shapes the face (truth with the rest offset)
    rotation: np.ndarray          # (T, 3, 3) head -> camera
    translation: np.ndarray       # (T, 3)
    identity: np.ndarray          # (100,)
    landmarks478: np.ndarray      # (T, 478, 3) frame pixels + relative depth
    landmarks146: np.ndarray      # (T, 146, 2)
    inside: np.ndarray            # (T,) fraction of the 478 landmarks inside the frame
    rest_offset: dict = field(default_factory=dict)
    camera: CameraConfig = field(default_factory=lambda: VIDEO_CAMERA)
    fps: float = FPS

    @property
    def name(self) -> str:
        tag = "-offset" if self.rest_offset else ""
        return f"{self.kind}{tag}-{self.split}{self.seed}"

    def __len__(self) -> int:
        return len(self.coeffs)

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        names = sorted(self.rest_offset)
        return {"coeffs": self.coeffs, "geometry_coeffs": self.geometry_coeffs, "rotation": self.rotation,
                "translation": self.translation, "identity": self.identity, "landmarks478": self.landmarks478,
                "landmarks146": self.landmarks146, "inside": self.inside, "fps": np.float32(self.fps),
                "camera": np.array([self.camera.focal, self.camera.centre, self.camera.centre, self.camera.size],
                                   np.float32),
                "rest_offset_names": np.array(names), "rest_offset": np.array([self.rest_offset[n] for n in names],
                                                                              np.float32)}


def _ease(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """n frames from a toward b (b excluded) on a smoothstep."""
    s = np.arange(n) / n
    s = s * s * (3 - 2 * s)
    return a[None] * (1 - s[:, None]) + b[None] * s[:, None]


def _keyframed(keys: np.ndarray, every: int, t: int) -> np.ndarray:
    """(T, D) eased path through ``keys`` (K, D), one key every ``every`` frames."""
    out = [_ease(keys[i], keys[i + 1], every) for i in range(len(keys) - 1)]
    return np.concatenate(out)[:t]


def _blink_profile() -> np.ndarray:
    return np.array([0.5, 1.0, 1.0, 0.67, 0.33])


def _trajectory(kind: str, t: int, rng: np.random.Generator, engine: DataEngine, g: torch.Generator):
    """(coeffs (T, 52), euler (T, 3) yaw/pitch/roll rad, shift (T, 2) px from the frame centre)."""
    idx = {n: i for i, n in enumerate(blendshape_names())}
    base_pose = np.radians([rng.uniform(-12, 12), rng.uniform(-8, 8), rng.uniform(-5, 5)])
    base_shift = rng.uniform(-25, 25, 2)
    near_neutral = engine.prior.sample(1, g)[0].numpy() * 0.25
    near_neutral[[idx["eyeBlinkLeft"], idx["eyeBlinkRight"], idx["jawOpen"], idx["mouthClose"]]] = 0.0
    coeffs = np.tile(near_neutral, (t, 1))
    euler = np.tile(base_pose, (t, 1))
    shift = np.tile(base_shift, (t, 1))
    time = np.arange(t) / FPS
    # a tiny sway everywhere (nobody holds still to the pixel)
    for k, amp in enumerate(np.radians([0.3, 0.3, 0.2])):
        euler[:, k] += amp * np.sin(2 * np.pi * rng.uniform(0.1, 0.4) * time + rng.uniform(0, 2 * np.pi))
    shift += 0.3 * np.sin(2 * np.pi * rng.uniform(0.1, 0.4, 2) * time[:, None] + rng.uniform(0, 2 * np.pi, 2))
    if kind == "smooth":
        every = 24
        keys = engine.prior.sample(t // every + 2, g).numpy() * 0.8
        coeffs = _keyframed(keys, every, t)
        pose_keys = np.radians(rng.uniform([-20, -12, -8], [20, 12, 8], (t // 30 + 2, 3)))
        euler = euler + _keyframed(pose_keys, 30, t)
        shift = shift + _keyframed(rng.uniform(-20, 20, (t // 30 + 2, 2)), 30, t)
    elif kind == "blink":
        for start in (15, 45, 70):
            p = _blink_profile()
            for e in ("eyeBlinkLeft", "eyeBlinkRight"):
                coeffs[start:start + len(p), idx[e]] = p
    elif kind == "mouth_step":
        coeffs[30:60, idx["jawOpen"]] = 0.7
        coeffs[60:75, idx["jawOpen"]] = np.linspace(0.7, 0.0, 16)[1:]
    elif kind == "turn_step":
        turn = np.radians(30.0) * np.concatenate([np.zeros(30), [1 / 3, 2 / 3], np.ones(28), [2 / 3, 1 / 3],
                                                 np.zeros(t - 62)])
        euler[:, 0] += turn
    elif kind == "leave":
        out = VIDEO_CAMERA.size * 0.75 - base_shift[0]       # far enough right that the face is gone
        path = np.concatenate([np.zeros(20), _ease(np.zeros(1), np.ones(1) * out, 25)[:, 0], np.full(20, out),
                               _ease(np.ones(1) * out, np.zeros(1), 25)[:, 0], np.zeros(t - 90)])
        shift[:, 0] += path
    elif kind == "calib":
        p = _blink_profile()
        for e in ("eyeBlinkLeft", "eyeBlinkRight"):
            coeffs[40:40 + len(p), idx[e]] = p
        bump = lambda n, peak: peak * np.sin(np.linspace(0, np.pi, n)) ** 2  # noqa: E731
        for e in ("mouthSmileLeft", "mouthSmileRight"):
            coeffs[60:84, idx[e]] = bump(24, 0.8)
        coeffs[95:119, idx["jawOpen"]] = bump(24, 0.7)
        coeffs[:30] = near_neutral
    elif kind != "still":
        raise ValueError(f"unknown sequence kind {kind!r}; known: {', '.join(KINDS)}")
    jo, mc = idx["jawOpen"], idx["mouthClose"]
    coeffs[:, mc] = np.minimum(coeffs[:, mc], coeffs[:, jo])
    return np.clip(coeffs, 0, 1).astype(np.float32), euler, shift


def sample_rest_offset(rng: np.random.Generator) -> dict[str, float]:
    return {n: float(rng.uniform(lo, hi)) for n, (lo, hi) in REST_OFFSET_RANGES.items()}


def make_sequence(kind: str, seed: int = 0, split: str = "test", rest_offset: dict | bool | None = None,
                  engine: DataEngine | None = None) -> Sequence:
    """One seeded sequence; ``rest_offset=True`` draws one from ``REST_OFFSET_RANGES``."""
    if kind not in KINDS:
        raise ValueError(f"unknown sequence kind {kind!r}; known: {', '.join(KINDS)}")
    if split not in SPLIT_BASE:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLIT_BASE)}")
    engine = engine or video_engine()
    s = VIDEO_SEED_OFFSET + SPLIT_BASE[split] + seed
    g = torch.Generator().manual_seed(s)
    rng = np.random.default_rng(s)
    t = FRAMES[kind]
    identity = torch.randn(1, 100, generator=g)
    coeffs, euler, shift = _trajectory(kind, t, rng, engine, g)
    if rest_offset is True:
        rest_offset = sample_rest_offset(rng)
    rest_offset = dict(rest_offset or {})
    geom = coeffs.copy()
    idx = {n: i for i, n in enumerate(blendshape_names())}
    for n, r in rest_offset.items():
        geom[:, idx[n]] = r + (1 - r) * coeffs[:, idx[n]]
    cam = engine.cfg.camera
    rot = euler_to_matrix(*(torch.from_numpy(euler[:, k]).float() for k in range(3)))
    iod = rng.uniform(60, 80)
    dist = cam.focal * IOD_CM / iod
    neutral = engine.face.landmarks(identity, torch.zeros(1, 52), None)              # (1, 478, 3) head cm
    c = (neutral @ rot.transpose(1, 2)).mean(1)                                        # (T, 3)
    sh = torch.from_numpy(shift).float()
    trans = torch.stack([sh[:, 0] * dist / cam.focal - c[:, 0], -sh[:, 1] * dist / cam.focal - c[:, 1],
                         -dist - c[:, 2]], 1)
    ids = identity.expand(t, -1)
    p_head = engine.face.landmarks(ids, torch.from_numpy(geom), None)
    px = engine.project(p_head, rot, trans)
    depth = px[..., 2:]
    z = (depth - depth.mean(1, keepdim=True)) * cam.focal / depth.mean(1, keepdim=True)
    lm478 = torch.cat([px[..., :2], z], -1).numpy().astype(np.float32)
    xy = lm478[..., :2]
    inside = ((xy >= 0) & (xy < cam.size)).all(-1).mean(-1).astype(np.float32)
    return Sequence(kind, seed, split, coeffs, geom.astype(np.float32), rot.numpy().astype(np.float32),
                    trans.numpy().astype(np.float32), identity[0].numpy(), lm478,
                    np.ascontiguousarray(lm478[:, list(engine.sub), :2]), inside, rest_offset, cam)


_ENGINE = None


def video_engine() -> DataEngine:
    """The data engine with the video camera (built once)."""
    global _ENGINE
    if _ENGINE is None:
        from models.face.data_engine import EngineConfig
        _ENGINE = DataEngine(EngineConfig(camera=VIDEO_CAMERA))
    return _ENGINE
