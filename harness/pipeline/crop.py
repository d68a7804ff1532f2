"""Crop and warp geometry: the square box crop, the tracked crop a previous pass's landmarks define,
the warp of an image to the landmark model's 256x256 input and the points' way back to the image."""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from models.errors import BadInput

CROP = 256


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
    scaled; ``m`` is the (2, 3) image -> crop similarity. The matrix, its inverse and the corners are computed
    once per crop (the video loop asks for them several times a frame)."""
    m: tuple

    @classmethod
    def from_landmarks(cls, lm_image: np.ndarray) -> "TrackedCrop":
        """Raises ValueError on landmarks no crop can be made from (non-finite, all at one point)."""
        from models.landmarks.tracking import align_matrix
        m = align_matrix(lm_image, size=CROP)
        if not np.isfinite(m).all():
            raise ValueError("tracked crop: non-finite similarity")
        return cls(tuple(map(tuple, m.tolist())))

    @cached_property
    def _matrix(self) -> np.ndarray:
        m = np.asarray(self.m, np.float64)
        m.setflags(write=False)
        return m

    @cached_property
    def _inverse(self) -> np.ndarray:
        from models.landmarks.tracking import invert
        mi = invert(self._matrix)
        mi.setflags(write=False)
        return mi

    def matrix(self) -> np.ndarray:
        return self._matrix

    def apply(self, img: np.ndarray) -> np.ndarray:
        return warp_to_crop(img, self._matrix)

    def to_image(self, lm: np.ndarray) -> np.ndarray:
        from models.landmarks.tracking import map_points
        return map_points(lm, self._inverse).astype(np.float64)

    @cached_property
    def _corners(self) -> np.ndarray:
        mi = self._inverse
        c = _CROP_CORNERS @ mi[:, :2].T + mi[:, 2]
        c.setflags(write=False)
        return c

    def corners(self) -> np.ndarray:
        return self._corners

    @cached_property
    def side(self) -> float:
        """Side in image pixels."""
        (a, b, _), (c, d, _) = self.m
        return CROP / math.sqrt(abs(a * d - b * c))

    def describe(self) -> str:
        m = self.matrix()
        roll = float(np.degrees(np.arctan2(m[1, 0], m[0, 0])))
        cx, cy = self.corners().mean(0)
        return f"tracked crop centre=({cx:.0f},{cy:.0f}) side={self.side:.0f} roll={-roll:.1f} deg"


_CROP_CORNERS = np.array([[0, 0], [CROP, 0], [CROP, CROP], [0, CROP]], np.float64)


def crop_input(img: np.ndarray, crop) -> np.ndarray:
    """The landmark model's [1, 256, 256, 3] float32 input in [0, 1] of ``img`` through ``crop`` (one pass over
    the pixels: the cast and the scale in one ufunc)."""
    return np.multiply(crop.apply(img), np.float32(1 / 255.0), dtype=np.float32)[None]


def upright_points(pts: np.ndarray, crop) -> np.ndarray:
    """(K, 2) image points shifted and scaled as the crop is, not rotated, as a [1, K, 2] float32 array: the
    blendshape model's input stays in crop-sized numbers (fp16 variants keep their precision on large photos)
    and its head rotation stays the camera's."""
    c = crop.corners().mean(0)
    return np.ascontiguousarray(((pts[:, :2] - c) * (CROP / crop.side) + CROP / 2)[None], np.float32)


def warp_to_crop(img: np.ndarray, m: np.ndarray) -> np.ndarray:
    """The (256, 256, 3) crop of ``img`` through the (2, 3) image -> crop similarity ``m`` (corner
    coordinates); outside the image is black. A strong shrink first averages whole pixel blocks (no
    aliasing), the remaining similarity is one bilinear warp. The 2x3 algebra is done on plain floats: a
    frame of the video loop warps once, and numpy's small-matrix calls cost more than the arithmetic."""
    import cv2

    from models.landmarks.tracking import invert
    (a, b, tx), (c, d, ty) = np.asarray(m, np.float64).tolist()
    h, w = img.shape[:2]
    f = 1.0 / math.sqrt(abs(a * d - b * c))
    # Only the part of the image the crop covers is resampled: a small face in a large frame costs its own
    # size, not the frame's. The margin keeps the area averaging and the bilinear taps of edge pixels inside.
    mi = invert(m)
    corners = _CROP_CORNERS @ mi[:, :2].T + mi[:, 2]
    pad = int(2 * f) + 2
    x0, y0 = (max(0, int(math.floor(corners[:, i].min())) - pad) for i in (0, 1))
    x1, y1 = min(w, int(math.ceil(corners[:, 0].max())) + pad), min(h, int(math.ceil(corners[:, 1].max())) + pad)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((CROP, CROP) + img.shape[2:], img.dtype)
    img, (h, w) = img[y0:y1, x0:x1], (y1 - y0, x1 - x0)
    tx, ty = tx + a * x0 + b * y0, ty + c * x0 + d * y0                 # region -> image -> crop
    k = int(round(f))
    if f > 1.5 and h >= k and w >= k:
        # Shrink by a whole factor k (whole k x k blocks: cv2's exact box-filter path, ~20x faster than a
        # fractional INTER_AREA), so the bilinear warp only has the remaining factor f / k in [0.75, 1.25].
        h, w = h - h % k, w - w % k
        img = cv2.resize(img[:h, :w], (w // k, h // k), interpolation=cv2.INTER_AREA)
        a, b, c, d = a * k, b * k, c * k, d * k                        # shrunk -> region -> crop
    # corner coordinates -> pixel centres: x' = M (x + 0.5) - 0.5
    mc = np.array([[a, b, tx + 0.5 * (a + b) - 0.5], [c, d, ty + 0.5 * (c + d) - 0.5]])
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
