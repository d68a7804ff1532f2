"""Image -> face crop -> landmark model -> 146 subset -> blendshape model -> 52 scores + head rotation.

Each model is a :class:`Stage`: a registered name (torch, shipped weights) or
an exported file (``.onnx`` / ``.tflite``) run in-process on one of the
harness backends, so the two stages may use different variants. The crop is a
square resampled to 256x256: the image's centred square by default, or one
made from a face box (``box``: x0, y0, x1, y1 in image pixels), squared and
widened by ``margin`` (renders in training have the face box at about half
the crop). On a still image the landmarks of that box crop then define a
tracked crop (``TrackedCrop``: eyes level, face centred and scaled, as
MediaPipe's tracker crops) and a second landmark pass on it gives the result.
Landmarks go back to image pixels through the crop's similarity (z scales with
it); the blendshape model reads the 146 points in an upright frame (image
pixels shifted and scaled as the crop is, not rotated), so its rotation is the
camera's.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.errors import BadInput

CROP = 256
FILE_BACKENDS = {".onnx": "onnxruntime", ".tflite": "litert"}


# ---- images ---------------------------------------------------------------------------------
IMAGE_FORMATS = ("PNG", "JPEG", "BMP", "GIF", "TIFF", "WEBP", "PPM")    # PIL decoders tried (JPEG covers MPO)
MAX_PIXELS = 1 << 26                  # 8192 x 8192; a larger declared size is refused before decoding


def load_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB. Grayscale, palette, RGBA (alpha dropped), CMYK and 16-bit images are
    converted; missing, empty, truncated, non-image, too large (declared size over ``MAX_PIXELS``,
    e.g. a decompression bomb) and too small files, and float images with NaN/inf, raise BadInput
    naming the file. Only ``IMAGE_FORMATS`` are decoded (no EPS/Ghostscript or other exotic
    decoders); PIL's warnings about odd files are silenced, the file either loads or is refused."""
    import warnings

    from PIL import Image, UnidentifiedImageError
    p = Path(path)
    try:
        if not p.exists():
            raise BadInput(f"{p}: image file not found")
        if p.is_dir():
            raise BadInput(f"{p}: is a directory, not an image file")
        if not p.is_file():
            raise BadInput(f"{p}: not a regular file")           # a FIFO would block, a device never end
        if p.stat().st_size == 0:
            raise BadInput(f"{p}: empty file")
    except OSError as e:                                           # e.g. a name too long
        raise BadInput(f"{p}: cannot access ({e.strerror or e})") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")                 # DecompressionBombWarning, corrupt EXIF, ...
            with Image.open(p, formats=IMAGE_FORMATS) as im:
                w, h = im.size
                if w * h > MAX_PIXELS:
                    raise BadInput(f"{p}: image too large ({w}x{h} px declared, limit {MAX_PIXELS} px)")
                im.load()
                return to_rgb8(im, str(p))
    except BadInput:
        raise
    except Image.DecompressionBombError:                    # PIL refuses in open() above 2x its own limit
        raise BadInput(f"{p}: image too large (declared size over {2 * Image.MAX_IMAGE_PIXELS} px)") from None
    except UnidentifiedImageError:
        raise BadInput(f"{p}: not an image file blendbench can read (format not recognized or not one of "
                       f"{'/'.join(IMAGE_FORMATS)}, or a pixel type PIL cannot decode, e.g. float RGB)") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise BadInput(f"{p}: unreadable or truncated image ({e})") from None


def to_rgb8(im, name: str = "image") -> np.ndarray:
    """A PIL image of any common mode as (H, W, 3) uint8 RGB."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(im, np.float64)
        if not np.isfinite(a).all():
            raise BadInput(f"{name}: float pixels include NaN or infinity")
        top = 65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0
        if im.mode == "F" and a.max() <= 1.0:
            top = 1.0
        a = np.clip(a / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        rgb = np.repeat(a[..., None], 3, -1)
    else:
        rgb = np.asarray(im.convert("RGB"), np.uint8)
    return check_image(rgb, name)


def check_image(img: np.ndarray, name: str = "image") -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise BadInput(f"{name}: expected an (H, W, 3) RGB image, got shape {a.shape}")
    if a.dtype == np.uint16:
        a = (a.astype(np.float64) / 257.0 + 0.5).astype(np.uint8)
    if a.dtype != np.uint8:
        raise BadInput(f"{name}: expected uint8 (or uint16) pixels, got {a.dtype}")
    if min(a.shape[:2]) < 16:
        raise BadInput(f"{name}: image too small ({a.shape[1]}x{a.shape[0]} px, need at least 16x16)")
    return np.ascontiguousarray(a[..., :3])


# ---- crop -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Crop:
    """Square region of the image: top-left corner (x0, y0) and side, in image pixels."""
    x0: float
    y0: float
    side: float

    @classmethod
    def centre(cls, w: int, h: int) -> "Crop":
        s = float(min(w, h))
        return cls((w - s) / 2, (h - s) / 2, s)

    @classmethod
    def from_box(cls, box, margin: float = 1.8) -> "Crop":
        x0, y0, x1, y1 = (float(v) for v in box)
        b = f"--box {x0:g},{y0:g},{x1:g},{y1:g}"
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
            raise BadInput(f"{b}: the four values must be finite numbers")
        if not (x1 > x0 and y1 > y0):
            raise BadInput(f"{b}: need x1 > x0 and y1 > y0")
        margin = float(margin)
        if not (math.isfinite(margin) and margin > 0):
            raise BadInput(f"--margin {margin:g}: must be a positive number")
        s = max(x1 - x0, y1 - y0) * margin
        if not math.isfinite(s):
            raise BadInput(f"{b}: box too large")
        if s < 1:
            raise BadInput(f"{b}: crop side {s:g} px (box side x margin {margin:g}) is under one pixel")
        return cls((x0 + x1) / 2 - s / 2, (y0 + y1) / 2 - s / 2, s)

    def matrix(self) -> np.ndarray:
        """(2, 3) image -> crop pixels (corner coordinates)."""
        k = CROP / self.side
        return np.array([[k, 0, -k * self.x0], [0, k, -k * self.y0]])

    def apply(self, img: np.ndarray) -> np.ndarray:
        """The (256, 256, 3) crop; outside the image is black."""
        return warp_to_crop(img, self.matrix())

    def to_image(self, lm: np.ndarray) -> np.ndarray:
        """(K, 3) crop landmarks -> image pixels (z in image pixels too)."""
        k = self.side / CROP
        out = np.asarray(lm, np.float64) * k
        out[:, 0] += self.x0
        out[:, 1] += self.y0
        return out

    def corners(self) -> np.ndarray:
        """(4, 2) corners in image pixels, clockwise from the top left."""
        return np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64) * self.side + [self.x0, self.y0]

    def describe(self) -> str:
        return f"box crop x0={self.x0:.0f} y0={self.y0:.0f} side={self.side:.0f}"


@dataclass(frozen=True)
class TrackedCrop:
    """The crop a previous pass's landmarks define (``models.landmarks.tracking``): eyes level, face centred and
    scaled; ``m`` is the (2, 3) image -> crop similarity."""
    m: tuple

    @classmethod
    def from_landmarks(cls, lm_image: np.ndarray) -> "TrackedCrop":
        """Raises ValueError on landmarks no crop can be made from (non-finite, all at one point)."""
        from models.landmarks.tracking import align_matrix
        m = align_matrix(lm_image, size=CROP)
        if not np.isfinite(m).all():
            raise ValueError("tracked crop: non-finite similarity")
        return cls(tuple(map(tuple, m.tolist())))

    def matrix(self) -> np.ndarray:
        return np.asarray(self.m, np.float64)

    def apply(self, img: np.ndarray) -> np.ndarray:
        return warp_to_crop(img, self.matrix())

    def to_image(self, lm: np.ndarray) -> np.ndarray:
        from models.landmarks.tracking import invert, map_points
        return map_points(lm, invert(self.matrix())).astype(np.float64)

    def corners(self) -> np.ndarray:
        from models.landmarks.tracking import invert
        c = np.array([[0, 0], [CROP, 0], [CROP, CROP], [0, CROP]], np.float64)
        mi = invert(self.matrix())
        return c @ mi[:, :2].T + mi[:, 2]

    @property
    def side(self) -> float:
        """Side in image pixels."""
        return CROP / float(np.sqrt(abs(np.linalg.det(self.matrix()[:, :2]))))

    def describe(self) -> str:
        m = self.matrix()
        roll = float(np.degrees(np.arctan2(m[1, 0], m[0, 0])))
        cx, cy = self.corners().mean(0)
        return f"tracked crop centre=({cx:.0f},{cy:.0f}) side={self.side:.0f} roll={-roll:.1f} deg"


def crop_input(img: np.ndarray, crop) -> np.ndarray:
    """The landmark model's [1, 256, 256, 3] float32 input in [0, 1] of ``img`` through ``crop``."""
    return (crop.apply(img).astype(np.float32) * (1 / 255.0))[None]


def upright_points(pts: np.ndarray, crop) -> np.ndarray:
    """(K, 2) image points shifted and scaled as the crop is, not rotated, as a [1, K, 2] float32 array: the
    blendshape model's input stays in crop-sized numbers (fp16 variants keep their precision on large photos)
    and its head rotation stays the camera's."""
    c = crop.corners().mean(0)
    return np.ascontiguousarray(((pts[:, :2] - c) * (CROP / crop.side) + CROP / 2)[None], np.float32)


def warp_to_crop(img: np.ndarray, m: np.ndarray) -> np.ndarray:
    """The (256, 256, 3) crop of ``img`` through the (2, 3) image -> crop similarity ``m`` (corner
    coordinates); outside the image is black. A strong shrink first averages whole pixel blocks (no
    aliasing), the remaining similarity is one bilinear warp."""
    import cv2
    m = np.vstack([m, [0, 0, 1]])
    h, w = img.shape[:2]
    f = 1.0 / float(np.sqrt(abs(np.linalg.det(m[:2, :2]))))
    # Only the part of the image the crop covers is resampled: a small face in a large frame costs its own
    # size, not the frame's. The margin keeps the area averaging and the bilinear taps of edge pixels inside.
    corners = (np.linalg.inv(m) @ np.array([[0, CROP, CROP, 0], [0, 0, CROP, CROP], [1, 1, 1, 1]]))[:2]
    pad = int(2 * f) + 2
    x0, y0 = (max(0, int(np.floor(corners[i].min())) - pad) for i in (0, 1))
    x1, y1 = min(w, int(np.ceil(corners[0].max())) + pad), min(h, int(np.ceil(corners[1].max())) + pad)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((CROP, CROP) + img.shape[2:], img.dtype)
    img, (h, w) = img[y0:y1, x0:x1], (y1 - y0, x1 - x0)
    m = m @ np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]])         # region -> image -> crop
    k = int(round(f))
    if f > 1.5 and h >= k and w >= k:
        # Shrink by a whole factor k (whole k x k blocks: cv2's exact box-filter path, ~20x faster than a
        # fractional INTER_AREA), so the bilinear warp only has the remaining factor f / k in [0.75, 1.25].
        h, w = h - h % k, w - w % k
        img = cv2.resize(img[:h, :w], (w // k, h // k), interpolation=cv2.INTER_AREA)
        m = m @ np.diag([k, k, 1.0])                    # shrunk -> region -> crop
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    mc = (np.linalg.inv(half) @ m @ half)[:2]
    return cv2.warpAffine(img, mc, (CROP, CROP), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def parse_box(text: str) -> tuple[float, float, float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise BadInput(f"--box {text!r}: expected four numbers x0,y0,x1,y1") from None
    if len(vals) != 4:
        raise BadInput(f"--box {text!r}: expected four numbers x0,y0,x1,y1, got {len(vals)}")
    return vals


def crop_for(img: np.ndarray, box=None, margin: float = 1.8, name: str = "image") -> Crop:
    """The crop of ``img``: its centred square, or the square made from ``box`` (x0, y0, x1, y1 in
    image pixels, see :meth:`Crop.from_box`). A box may stick out of the image (the crop is padded
    black) but must overlap it."""
    h, w = img.shape[:2]
    if box is None:
        return Crop.centre(w, h)
    crop = Crop.from_box(box, margin)
    x0, y0, x1, y1 = (float(v) for v in box)
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        raise BadInput(f"--box {x0:g},{y0:g},{x1:g},{y1:g}: outside the image ({name} is {w}x{h} px)")
    return crop


# ---- stages ---------------------------------------------------------------------------------
class Stage:
    """One model: a registered name (torch) or an exported .onnx/.tflite file on a harness backend.
    ``__call__(array)`` feeds the model's one input and returns its outputs in the registry's order."""

    def __init__(self, ref: str, backend: str | None = None, threads: int = 1, checkpoint: str | None = None):
        self.ref = ref
        suffix = Path(ref).suffix
        if suffix in FILE_BACKENDS:
            from harness.backends import BACKENDS
            name = backend or FILE_BACKENDS[suffix]
            if name not in BACKENDS:
                raise BadInput(f"--backend {name!r}: unknown; known: {', '.join(BACKENDS)}")
            b = BACKENDS[name]()
            ok, why = b.available()
            if not ok:
                raise BadInput(f"{ref}: backend {name} unavailable ({why})")
            if not Path(ref).is_file():
                raise BadInput(f"{ref}: model file not found")
            b.load(Path(ref), threads)
            self.kind = f"{name}:{Path(ref).name}"
            self._in = b.input_meta()[0][0]
            self._outs = b.output_names()
            self._run = b.run
        else:
            import torch

            from models.registry import get_model, load_model
            torch.set_num_threads(threads)
            try:
                spec = get_model(ref)
            except KeyError as e:
                raise BadInput(str(e.args[0])) from None
            try:
                module = load_model(ref, checkpoint)
            except ValueError as e:
                raise BadInput(str(e)) from None
            self.kind = f"torch:{ref}"
            self._in = spec.inputs[0].name
            self._outs = [t.name for t in spec.outputs]

            def run(feeds):
                with torch.inference_mode():
                    outs = module(torch.from_numpy(feeds[self._in]))
                return {n: o.numpy() for n, o in zip(self._outs, outs)}
            self._run = run

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        out = self._run({self._in: np.ascontiguousarray(x, np.float32)})
        return [out[n] for n in self._outs]


# ---- the pipeline ---------------------------------------------------------------------------
@dataclass
class Result:
    landmarks: np.ndarray                 # (478, 3) image pixels
    blendshapes: dict[str, float]         # 52 names -> score in [0, 1]
    rotation: np.ndarray                  # (3, 3) camera-from-head
    crop: "Crop | TrackedCrop"
    crop_landmarks: np.ndarray            # (478, 3) crop pixels
    ms: dict[str, float] = field(default_factory=dict)
    passes: int = 1                       # landmark passes behind the result (2: on the tracked crop)

    def to_json(self) -> dict:
        return {"landmarks": np.round(self.landmarks, 3).tolist(),
                "blendshapes": {k: round(float(v), 6) for k, v in self.blendshapes.items()},
                "rotation": np.round(self.rotation, 6).tolist()}

    def top(self, k: int = 8) -> list[tuple[str, float]]:
        items = [(n, s) for n, s in self.blendshapes.items() if n != "_neutral"]
        return sorted(items, key=lambda t: -t[1])[:k]


class Pipeline:
    """``passes=2`` (default, a still image): the box crop's landmarks define a tracked crop (eyes level,
    face centred and scaled, ``models.landmarks.tracking``) and a second landmark pass on it gives the result, as
    MediaPipe's tracker feeds its mesh model; in a video the previous frame's landmarks would make that
    crop, so a frame costs one landmark pass. ``passes=1``: the box crop only. If the first pass gives
    landmarks no crop can be made from, the first pass is the result (``Result.passes`` says which)."""

    def __init__(self, landmarks: str = "landmarks", blendshapes: str = "blendshapes", backend: str | None = None,
                 threads: int = 1, box=None, margin: float = 1.8, passes: int = 2):
        from models.face.topology import blendshape_names, subset146
        if passes not in (1, 2):
            raise BadInput(f"--passes {passes}: must be 1 (box crop) or 2 (box crop, then tracked crop)")
        self.landmark_stage = Stage(landmarks, backend, threads)
        self.blendshape_stage = Stage(blendshapes, backend, threads)
        self.box, self.margin, self.passes = box, margin, passes
        self.sub, self.names = subset146(), blendshape_names()

    def crop_for(self, img: np.ndarray) -> Crop:
        return crop_for(img, self.box, self.margin)

    def _landmarks(self, img: np.ndarray, crop) -> np.ndarray:
        (lm,) = self.landmark_stage(crop_input(img, crop))
        return np.asarray(lm, np.float32).reshape(478, 3)

    def __call__(self, img: np.ndarray) -> Result:
        import torch

        from models.blendshapes.mixer import rotation_from_6d
        t0 = time.perf_counter()
        img = check_image(img)
        crop = self.crop_for(img)
        lm = self._landmarks(img, crop)
        t1 = time.perf_counter()
        ms = {"landmarks": (t1 - t0) * 1e3}
        passes = 1
        if self.passes == 2:
            try:
                tracked = TrackedCrop.from_landmarks(crop.to_image(lm))
            except ValueError:
                tracked = None
            if tracked is not None:
                crop, lm, passes = tracked, self._landmarks(img, tracked), 2
                ms["landmarks_tracked"] = (time.perf_counter() - t1) * 1e3
        t2 = time.perf_counter()
        lm_image = crop.to_image(lm)
        pts = upright_points(lm_image[self.sub], crop)
        coef, r6 = self.blendshape_stage(pts)
        t3 = time.perf_counter()
        scores = np.clip(np.asarray(coef, np.float64).reshape(-1), 0.0, 1.0)
        rot = rotation_from_6d(torch.from_numpy(np.asarray(r6, np.float32).reshape(1, 6))).numpy()[0]
        named = dict(zip(self.names, scores.tolist()))
        t4 = time.perf_counter()
        ms.update(blendshapes=(t3 - t2) * 1e3, post=(t4 - t3) * 1e3, total=(t4 - t0) * 1e3)
        return Result(lm_image, named, rot.astype(np.float64), crop, lm, ms, passes)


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


def measure_pre_post_ms(n: int = 300, frame: tuple[int, int] = (640, 480), seed: int = 0,
                        face_iod_px: float = 120.0) -> dict:
    """p90 / p50 of the full pipeline's app-side work per video frame, without the two models: the
    tracked crop from the previous frame's landmarks and its warp of a ``frame``-sized RGB image to the
    [1, 256, 256, 3] float input, landmarks back to the image, the 146 subset, scores -> names and the 6D
    rotation -> 3x3 (what ``harness.budget`` adds to the stage latencies of the "full" pipeline, which
    counts one landmark pass per frame: a still image's first, box-crop pass is not a frame's cost).
    The previous frame's face is MediaPipe's canonical mesh, frontal, centred, with ``face_iod_px``
    between the outer eye corners (120 px: a front camera at arm's length; its tracked crop is ~440 px,
    so the warp area-averages first, as most frames do)."""
    import torch

    from models.blendshapes.mixer import rotation_from_6d
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, blendshape_names, canonical_mesh, subset146
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (frame[1], frame[0], 3), dtype=np.uint8)
    lm = rng.uniform(0, CROP, (478, 3)).astype(np.float32)
    v = canonical_mesh()[0].astype(np.float64)
    k = face_iod_px / np.linalg.norm(v[LEFT_EYE_OUTER, :2] - v[RIGHT_EYE_OUTER, :2])
    prev = np.stack([frame[0] / 2 + k * v[:, 0], frame[1] / 2 - k * v[:, 1], k * v[:, 2]], 1)
    scores, r6 = rng.uniform(0, 1, 52), rng.normal(size=(1, 6)).astype(np.float32)
    sub, names = subset146(), blendshape_names()
    times = np.empty(n)
    for i in range(n + 20):
        t0 = time.perf_counter()
        crop = TrackedCrop.from_landmarks(prev)
        x = crop_input(img, crop)
        back = crop.to_image(lm)
        pts = upright_points(back[sub], crop)
        named = dict(zip(names, np.clip(scores, 0, 1).tolist()))
        rot = rotation_from_6d(torch.from_numpy(r6)).numpy()
        if i >= 20:
            times[i - 20] = (time.perf_counter() - t0) * 1e3
    assert x.shape == (1, CROP, CROP, 3) and pts.shape == (1, 146, 2) and len(named) == 52
    assert rot.shape == (1, 3, 3) and back.shape == (478, 3)
    return {"p90_ms": float(np.percentile(times, 90)), "p50_ms": float(np.median(times)), "n": n,
            "frame": list(frame)}
