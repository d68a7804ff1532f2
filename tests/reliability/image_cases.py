"""What the image fuzzers share (``test_fuzz_images.py``, ``test_fuzz_boxes.py``): the hypothesis settings, the
per-category counts docs/reliability.md quotes, the loader as ``blendbench run`` drives it, and the image-file
generators (every mode and format Pillow writes, cv2's 16-bit/float files, truncations, bit flips, random bytes,
decompression-bomb headers)."""
from __future__ import annotations

import io
import math
import struct
import zlib
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from PIL import Image

from harness.pipeline import MAX_PIXELS, crop_for, load_image, parse_box
from models.errors import BadInput

REPO = Path(__file__).resolve().parents[2]
TINY = ("landmarks-tiny", "blendshapes-tiny")
FUZZ = settings(max_examples=200, deadline=60000, suppress_health_check=list(HealthCheck), derandomize=True,
                database=None)                     # no replay of stored examples: the counts are the same every run
BOMB_SIDE = math.isqrt(MAX_PIXELS) + 8          # 8200: BOMB_SIDE**2 > MAX_PIXELS
COUNTS: dict[str, dict[str, int]] = {}
KINDS: dict[str, dict[str, int]] = {}        # image-file examples by kind (for the docs)


def count(category: str, result: str) -> None:
    c = COUNTS.setdefault(category, {"cases": 0, "clear_error": 0, "accepted": 0})
    c["cases"] += 1
    c[result] += 1


def load_and_crop(path, box_text: str | None = None, margin: float = 1.8):
    """What ``blendbench run`` does with its IMAGE and --box/--margin before loading a model."""
    img = load_image(path)
    box = parse_box(box_text) if box_text is not None else None
    crop = crop_for(img, box, margin, str(path))
    return img, crop, crop.apply(img)


def outcome(category: str, fn, *args, names: str):
    """The loader's value, or the BadInput it raised (one line, naming ``names``); nothing else."""
    try:
        out = fn(*args)
    except BadInput as e:
        msg = str(e)
        assert msg and "\n" not in msg and names in msg, (names, msg)
        count(category, "clear_error")
        return e
    count(category, "accepted")
    return out


# ---------------------------------------------------------------- image files
# mode -> formats Pillow writes that mode in (and reads back as something convertible)
MODES = {"L": ["PNG", "JPEG", "BMP", "TIFF", "WEBP", "PPM"], "RGB": ["PNG", "JPEG", "BMP", "TIFF", "WEBP", "PPM"],
         "RGBA": ["PNG", "TIFF", "WEBP"], "P": ["PNG", "GIF", "TIFF"], "LA": ["PNG", "TIFF"],
         "1": ["PNG", "BMP", "TIFF"],
         "PA": ["TIFF"], "CMYK": ["JPEG", "TIFF"], "YCbCr": ["TIFF"], "LAB": ["TIFF"], "I;16": ["PNG", "TIFF"],
         "I": ["TIFF"], "F": ["TIFF"]}
LOSSLESS = {"PNG", "BMP", "TIFF", "PPM", "GIF"}
SUFFIX = {"PNG": ".png", "JPEG": ".jpg", "BMP": ".bmp", "TIFF": ".tif", "WEBP": ".webp", "PPM": ".ppm", "GIF": ".gif"}
MAGIC = [b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xe0", b"GIF89a", b"BM", b"II*\x00", b"MM\x00*",
         b"RIFF\x00\x00\x00\x00WEBPVP8 ", b"P6\n", b"%!PS-Adobe-3.0 EPSF-3.0\n", b"\x00\x00\x01\x00", b"8BPS"]


def pil_image(mode: str, w: int, h: int, seed: int, fvals: str = "unit") -> Image.Image:
    rng = np.random.default_rng(seed)
    if mode == "1":
        return Image.fromarray(rng.random((h, w)) > 0.5)
    if mode == "I;16":
        return Image.fromarray(rng.integers(0, 65536, (h, w), dtype=np.uint16))
    if mode == "I":
        return Image.fromarray(rng.integers(-2**31, 2**31 - 1, (h, w), dtype=np.int32))
    if mode == "F":
        a = rng.random((h, w)).astype(np.float32)
        if fvals == "wide":
            a = (a - 0.2) * 70000
        elif fvals in ("nan", "inf"):
            a.flat[rng.integers(0, a.size)] = np.nan if fvals == "nan" else -np.inf
        return Image.fromarray(a)
    n = len(Image.new(mode, (1, 1)).getbands()) if mode != "P" else 1
    return Image.frombytes(mode, (w, h), rng.integers(0, 256, w * h * n, dtype=np.uint8).tobytes())


def encode(im: Image.Image, fmt: str) -> bytes:
    buf = io.BytesIO()
    im.save(buf, fmt)
    return buf.getvalue()


def cv2_image(kind: str, w: int, h: int, seed: int) -> tuple[bytes, np.ndarray]:
    """16-bit / float files as cv2 writes them (BGR), and the RGB values expected from them (16 bit / 257)."""
    import cv2
    rng = np.random.default_rng(seed)
    if kind == "float-rgb.tif":
        a = rng.random((h, w, 3)).astype(np.float32)
        return cv2.imencode(".tiff", a)[1].tobytes(), np.zeros(0)
    ch = 4 if "rgba" in kind else 3
    a = rng.integers(0, 65536, (h, w, ch), dtype=np.uint16)
    rgb = a[..., [2, 1, 0]]
    return cv2.imencode(Path(kind).suffix, a)[1].tobytes(), (rgb.astype(np.float64) / 257.0)


def patch_size(data: bytes, fmt: str, w: int, h: int) -> bytes:
    """A valid small file whose header now declares w x h (the pixel data stays small)."""
    b = bytearray(data)
    if fmt == "PNG":
        b[16:24] = struct.pack(">II", w, h)
        b[29:33] = struct.pack(">I", zlib.crc32(bytes(b[12:29])) & 0xFFFFFFFF)
    elif fmt == "BMP":
        b[18:26] = struct.pack("<ii", w, h)
    elif fmt == "GIF":
        b[6:10] = struct.pack("<HH", w, h)
    else:                                   # JPEG: the first SOFn
        i = next(i for i in range(2, len(b) - 9) if b[i] == 0xFF and b[i + 1] in (0xC0, 0xC1, 0xC2))
        b[i + 5:i + 9] = struct.pack(">HH", h, w)
    return bytes(b)


@st.composite
def image_files(draw):
    """(kind, file bytes, expectation, reference, true suffix); expectation 'ok' / 'bad' / 'either'."""
    kind = draw(st.sampled_from(["pil"] * 6 + ["cv2"] * 2 + ["truncated"] * 3 + ["bitflip", "random", "random",
                                                                                  "magic", "empty", "bomb", "bomb"]))
    w, h, seed = draw(st.integers(16, 40)), draw(st.integers(16, 40)), draw(st.integers(0, 2**16))
    if draw(st.integers(0, 5)) == 3:                                 # tiny: 1x1, 2x3, ... (smaller than any crop)
        w, h = draw(st.sampled_from([(1, 1), (2, 3), (w, 15), (15, h)] + [(draw(st.integers(1, 15)), h)]))
    small = min(w, h) < 16
    if kind == "empty":
        return kind, b"", "bad", None, ".png"
    if kind == "random":
        return kind, draw(st.binary(min_size=1, max_size=600)), "either", None, ".png"
    if kind == "magic":
        return kind, draw(st.sampled_from(MAGIC)) + draw(st.binary(max_size=400)), "either", None, ".jpg"
    if kind == "cv2":
        sub = draw(st.sampled_from(["rgb16.png", "rgba16.png", "rgb16.tif", "float-rgb.tif"]))
        data, ref = cv2_image(sub, w, h, seed)
        # PIL cannot read a float RGB TIFF: a clear error (the 1-channel float TIFF, mode F, is read)
        return f"cv2 {sub}", data, "bad" if small or sub == "float-rgb.tif" else "ok", ref, \
            Path(sub).suffix
    if kind == "bomb":
        fmt = draw(st.sampled_from(["PNG", "BMP", "JPEG", "GIF"]))
        data = encode(pil_image("RGB" if fmt != "GIF" else "P", 16, 16, seed), fmt)
        top = 2**31 - 1 if fmt in ("PNG", "BMP") else 65535           # the header field's range
        bw, bh = draw(st.integers(BOMB_SIDE, top)), draw(st.integers(BOMB_SIDE, top))
        return f"bomb {fmt} {bw}x{bh}", patch_size(data, fmt, bw, bh), "bad", None, SUFFIX[fmt]
    if kind in ("truncated", "bitflip") and draw(st.booleans()):      # half of them: plain RGB PNG / JPEG
        mode, fmt = "RGB", draw(st.sampled_from(["PNG", "JPEG"]))
    else:
        mode = draw(st.sampled_from(list(MODES)))
        fmt = draw(st.sampled_from(MODES[mode]))
    fvals = draw(st.sampled_from(["unit", "unit", "wide", "nan", "inf"])) if mode == "F" else "unit"
    im = pil_image(mode, w, h, seed, fvals)
    data = encode(im, fmt)
    ref = np.asarray(im.convert("RGB")) if mode in ("L", "RGB", "RGBA", "P", "LA", "1", "PA") else None
    ref = ref if fmt in LOSSLESS else None
    name = f"{mode} {fmt} {w}x{h}" + (f" {fvals}" if mode == "F" else "")
    if kind == "truncated":
        return f"truncated {name}", data[:draw(st.integers(0, len(data) - 1))], "either", ref, SUFFIX[fmt]
    if kind == "bitflip":
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 6))):
            b[draw(st.integers(0, len(b) - 1))] ^= 1 << draw(st.integers(0, 7))
        return f"bitflip {name}", bytes(b), "either", None, SUFFIX[fmt]
    return name, data, "bad" if small or fvals in ("nan", "inf") else "ok", ref, SUFFIX[fmt]
