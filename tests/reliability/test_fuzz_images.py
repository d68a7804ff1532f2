"""Image fuzzing (hypothesis, >= 200 examples each) of ``blendbench run IMAGE [--box ...]``.

What ``run`` does before the models (``load_image`` -> ``parse_box`` -> ``crop_for`` -> ``Crop.apply``)
is driven directly: the image file either loads to an (H, W, 3) uint8 RGB array (any mode or bit
depth that converts sensibly: L, 1, P, PA, LA, RGBA, CMYK, YCbCr, LAB, I;16, I, F, 16-bit RGB(A)
written by cv2) and crops to (256, 256, 3) uint8, or raises ``BadInput`` with one line naming the
file. Bad files: empty, zero bytes, tiny (< 16 px a side), truncated at a random point (a second
fuzzer cuts only PNGs and JPEGs), bit flips, random bytes (with and without a format's magic), a
decompression-bomb header (PNG, BMP, JPEG, GIF declaring more than ``MAX_PIXELS``), float pixels with
NaN/inf, a float RGB TIFF (PIL cannot read it), a directory, a FIFO, a missing path, a name too long;
any extension (a valid file with a wrong one is fine).
``--box``: non-numeric, wrong count, NaN/inf, inverted, zero-area, sub-pixel, outside the image,
overflowing, and ``--margin`` <= 0 / NaN. The full pipeline (tiny registered models, seeded random
weights) runs on a handful of accepted files; a few cases go through ``blendbench`` in a subprocess.
"""
from __future__ import annotations

import io
import json
import math
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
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


@FUZZ
@given(image_files(), st.sampled_from([".png", ".jpg", ".tif", ".bmp", ".gif", ".txt", ""]), st.booleans())
def test_fuzz_image_files(case, ext, true_ext):
    kind, data, expect, ref, suffix = case
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"face{suffix if true_ext else ext}"     # else: any extension, often the wrong one
        path.write_bytes(data)
        out = outcome("image files", load_and_crop, path, names=str(path))
    w = kind.split()
    family = w[0] if w[0] in ("truncated", "bitflip", "bomb", "cv2", "random", "magic", "empty") else "encoded"
    family += f" {w[2]}" if family in ("truncated", "bitflip") else f" {w[1]}" if family == "cv2" else ""
    if family == "encoded" and expect == "bad":
        family += " (tiny or NaN/inf)"
    KINDS.setdefault(family, {"clear_error": 0, "accepted": 0})["clear_error" if isinstance(out, BadInput)
                                                               else "accepted"] += 1
    if expect != "either":
        assert isinstance(out, BadInput) == (expect == "bad"), (kind, expect, out if isinstance(out, BadInput)
                                                                else out[0].shape)
    if isinstance(out, BadInput):
        return
    img, crop, x = out
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and min(img.shape[:2]) >= 16, kind
    assert x.shape == (256, 256, 3) and x.dtype == np.uint8
    if ref is not None and ref.dtype == np.uint8:
        # lossless and not cut short in the pixels: exactly the picture (a truncated file that still
        # loads has lost only trailing chunks, never pixels)
        assert np.array_equal(img, ref), kind
    elif ref is not None and ref.size:
        assert np.abs(img - ref).max() <= 1.0, kind             # 16-bit -> 8-bit, RGB order kept


@st.composite
def truncated_files(draw):
    fmt = draw(st.sampled_from(["PNG", "JPEG"]))
    mode = draw(st.sampled_from(["RGB", "L"] + (["P", "RGBA", "I;16"] if fmt == "PNG" else ["CMYK"])))
    im = pil_image(mode, draw(st.integers(16, 64)), draw(st.integers(16, 64)), draw(st.integers(0, 2**16)))
    data = encode(im, fmt)
    cut = draw(st.one_of(st.integers(0, len(data) - 1), st.integers(max(0, len(data) - 40), len(data) - 1)))
    return fmt, mode, data[:cut], len(data) - cut, im


@FUZZ
@given(truncated_files())
def test_fuzz_truncated_png_jpeg(case):
    """A PNG or JPEG cut at a random point (a third of the cuts in the last 40 bytes): refused. A PNG may
    load only if no pixel was lost (cut in the trailing checksums or the IEND chunk: the last 20 bytes
    here), and then it is exactly the picture."""
    fmt, mode, data, missing, im = case
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"cut{SUFFIX[fmt]}"
        path.write_bytes(data)
        out = outcome("truncated PNG/JPEG", load_and_crop, path, names=str(path))
    KINDS.setdefault(f"truncation fuzzer {fmt}", {"clear_error": 0, "accepted": 0})[
        "clear_error" if isinstance(out, BadInput) else "accepted"] += 1
    if fmt == "JPEG":
        assert isinstance(out, BadInput), (fmt, mode, missing)
    if not isinstance(out, BadInput) and mode != "I;16":
        assert np.array_equal(out[0], np.asarray(im.convert("RGB"))), (fmt, mode, missing)


def test_named_inputs(tmp_path):
    """Each input of the checklist once, whatever the fuzzer happened to draw: (file, accepted?, words)."""
    good = encode(pil_image("RGB", 40, 30, 0), "PNG")
    jpg = encode(pil_image("RGB", 40, 30, 0), "JPEG")
    cases = {"empty.png": (b"", False, "empty file"),
             "1x1.png": (encode(pil_image("RGB", 1, 1, 0), "PNG"), False, "too small (1x1"),
             "2x3.png": (encode(pil_image("RGB", 2, 3, 0), "PNG"), False, "too small (2x3"),
             "16x16.png": (encode(pil_image("RGB", 16, 16, 0), "PNG"), True, ""),
             "gray.png": (encode(pil_image("L", 40, 30, 0), "PNG"), True, ""),
             "rgba.png": (encode(pil_image("RGBA", 40, 30, 0), "PNG"), True, ""),
             "palette.gif": (encode(pil_image("P", 40, 30, 0), "GIF"), True, ""),
             "palette.png": (encode(pil_image("P", 40, 30, 0), "PNG"), True, ""),
             "i16.png": (encode(pil_image("I;16", 40, 30, 0), "PNG"), True, ""),
             "cmyk.jpg": (encode(pil_image("CMYK", 40, 30, 0), "JPEG"), True, ""),
             "rgb16-cv2.png": (cv2_image("rgb16.png", 40, 30, 0)[0], True, ""),
             "rgba16-cv2.png": (cv2_image("rgba16.png", 40, 30, 0)[0], True, ""),
             "rgb16-cv2.tif": (cv2_image("rgb16.tif", 40, 30, 0)[0], True, ""),
             "float.tif": (encode(pil_image("F", 40, 30, 0), "TIFF"), True, ""),
             "float-wide.tif": (encode(pil_image("F", 40, 30, 0, "wide"), "TIFF"), True, ""),
             "float-nan.tif": (encode(pil_image("F", 40, 30, 0, "nan"), "TIFF"), False, "NaN"),
             "float-rgb-cv2.tif": (cv2_image("float-rgb.tif", 40, 30, 0)[0], False, "not an image file"),
             "cut.png": (good[:len(good) // 2], False, "truncated"),
             "cut-header.png": (good[:20], False, ""),
             "cut.jpg": (jpg[:len(jpg) // 2], False, "truncated"),
             "noise.png": (np.random.default_rng(1).bytes(700), False, "not an image file"),
             "png-really.jpg": (good, True, ""),
             "png-really.txt": (good, True, ""),
             "eps.png": (b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 40 30\n", False, "not an image file"),
             "bomb.png": (patch_size(good, "PNG", 100000, 100000), False, "too large"),
             "bomb-under-pil-limit.jpg": (patch_size(jpg, "JPEG", 9000, 9000), False, "too large (9000x9000"),
             "bomb.gif": (patch_size(encode(pil_image("P", 16, 16, 0), "GIF"), "GIF", 65535, 65535), False,
                          "too large"),
             }
    for name, (data, ok, words) in cases.items():
        (tmp_path / name).write_bytes(data)
        out = outcome("image files", load_and_crop, tmp_path / name, names=str(tmp_path / name))
        assert isinstance(out, BadInput) != ok and words in str(out if not ok else ""), (name, out)
    # paths that are not image files: a directory, a FIFO (opening it would block), a missing file, a
    # name too long for the file system, a path through a file; and a symlink to a good file (accepted)
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    (tmp_path / "a-dir.png").mkdir()
    (tmp_path / "link.png").symlink_to(tmp_path / "gray.png")
    paths = {tmp_path / "a-dir.png": "directory", fifo: "not a regular file", tmp_path / "missing.png": "not found",
             tmp_path / ("x" * 300 + ".png"): "cannot access", tmp_path / "gray.png" / "x.png": "not found"}
    for path, words in paths.items():
        out = outcome("image files", load_and_crop, path, names=str(path))
        assert isinstance(out, BadInput) and words in str(out), (path, out)
    assert not isinstance(outcome("image files", load_and_crop, tmp_path / "link.png", names="link"), BadInput)


# ---------------------------------------------------------------- --box / --margin
IMG_W, IMG_H = 48, 32
coords = st.one_of(st.floats(-80, 130), st.integers(-80, 130),
                   st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e308, -1e308, 1e-300, 5e-324, 1e30]))


@st.composite
def boxes(draw):
    kind = draw(st.sampled_from(["numbers"] * 3 + ["plausible"] * 3 + ["inverted", "zero-area", "outside", "text",
                                                                      "count", "tiny"]))
    x0, y0, x1, y1 = (draw(coords) for _ in range(4))
    if kind == "text":
        return kind, draw(st.one_of(st.text(max_size=20), st.sampled_from(["a,b,c,d", "1,2,3,x", ",,,", "0x10,0,4,4",
                                                                            "1;2;3;4", "nan", " "]))), 1.8
    if kind == "count":
        n = draw(st.sampled_from([0, 1, 2, 3, 5, 8]))
        return kind, ",".join(str(draw(st.integers(-5, 60))) for _ in range(n)), 1.8
    if kind == "inverted":
        x0, x1 = max(x0, x1), min(x0, x1)
    elif kind == "zero-area":
        x1 = x0 if draw(st.booleans()) else x1
        y1 = y0
    elif kind == "outside":
        x0, y0 = draw(st.sampled_from([(-500, 5), (5, -500), (IMG_W, 5), (5, IMG_H), (1000, 1000)]))
        x1, y1 = x0 + draw(st.integers(1, 400)), y0 + draw(st.integers(1, 400))
        if x0 == -500:
            x1 = min(x1, 0)
        if y0 == -500:
            y1 = min(y1, 0)
    elif kind == "plausible":                # near or on the image, 1-80 px a side
        x0, y0 = draw(st.floats(-30, 50)), draw(st.floats(-30, 35))
        x1, y1 = x0 + draw(st.floats(1, 80)), y0 + draw(st.floats(1, 80))
    elif kind == "tiny":
        x0, y0 = draw(st.floats(0, 40)), draw(st.floats(0, 30))
        x1, y1 = x0 + draw(st.floats(1e-12, 0.5)), y0 + draw(st.floats(1e-12, 0.5))
    margin = draw(st.one_of(st.just(1.8), st.just(1.8), st.floats(0.5, 4), st.sampled_from([0.0, -1.0, math.nan,
                                                                                             math.inf, 1e-6])))
    sep = draw(st.sampled_from([",", ", ", " ,"]))
    return kind, sep.join(repr(float(v)) if draw(st.booleans()) else str(v) for v in (x0, y0, x1, y1)), margin


def box_problem(text: str, margin: float) -> str | None:
    """The rule, written independently of the loader: four finite numbers, x1 > x0 and y1 > y0, a
    positive finite margin, a crop side (longer box side x margin) of at least one pixel that does not
    overflow ("box"), and some overlap with the image ("outside"). None: the box is fine."""
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        return "box"
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1, margin)) or margin <= 0 or not (x1 > x0 and y1 > y0):
        return "box"
    side = max(x1 - x0, y1 - y0) * margin
    if not (math.isfinite(side) and side >= 1):
        return "box"
    return None if x1 > 0 and y1 > 0 and x0 < IMG_W and y0 < IMG_H else "outside"


@pytest.fixture(scope="module")
def face_png(tmp_path_factory):
    p = tmp_path_factory.mktemp("box") / "face.png"
    pil_image("RGB", IMG_W, IMG_H, 1).save(p)
    return p


@FUZZ
@given(boxes())
def test_fuzz_box(face_png, case):
    kind, text, margin = case
    out = outcome("--box", load_and_crop, face_png, text, margin, names="--")     # names --box or --margin
    problem = box_problem(text, margin)
    assert isinstance(out, BadInput) == (problem is not None), (kind, text, margin, problem, out)
    if not isinstance(out, BadInput):
        img, crop, x = out
        assert all(math.isfinite(v) for v in (crop.x0, crop.y0, crop.side)) and crop.side >= 1
        assert x.shape == (256, 256, 3) and x.dtype == np.uint8
    elif problem == "outside":                   # the box is fine but for where it is: name the image and its size
        assert str(face_png) in str(out) and f"{IMG_W}x{IMG_H}" in str(out), (text, str(out))


# ---------------------------------------------------------------- full pipeline, a handful of accepted files
@pytest.fixture(scope="module")
def pipe():
    from harness.pipeline import Pipeline
    return Pipeline(*TINY)


def test_full_pipeline_on_accepted_images(pipe, tmp_path):
    from harness.pipeline import Pipeline
    files = {}
    for mode, fmt in (("L", "PNG"), ("RGBA", "PNG"), ("P", "GIF"), ("I;16", "PNG"), ("F", "TIFF"), ("CMYK", "JPEG"),
                      ("LA", "PNG")):
        files[f"{mode.replace(';', '')}{SUFFIX[fmt]}"] = encode(pil_image(mode, 37, 29, 3), fmt)
    files["rgb16.png"] = cv2_image("rgb16.png", 31, 40, 4)[0]
    files["really-a-png.jpg"] = encode(pil_image("RGB", 16, 16, 5), "PNG")        # wrong extension, minimum size
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
        img = load_image(tmp_path / name)
        for p in (pipe, Pipeline(*TINY, box=(-5.0, 3.0, 20.0, 25.0), margin=1.5)):    # centre crop; box half out
            res = p(img)
            v = np.array(list(res.blendshapes.values()))
            assert len(v) == 52 and ((v >= 0) & (v <= 1)).all(), name
            assert res.landmarks.shape == (478, 3) and np.isfinite(res.landmarks).all(), name
            count("full pipeline (tiny models)", "accepted")


# ---------------------------------------------------------------- the same through the CLI
def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    exe = shutil.which("blendbench")
    cmd = [exe] if exe else [sys.executable, "-m", "harness.cli"]
    return subprocess.run([*cmd, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def test_cli_bad_images_are_one_line_exit_2(tmp_path):
    good = tmp_path / "good.png"
    pil_image("RGB", 40, 30, 2).save(good)
    jpg = encode(pil_image("RGB", 40, 30, 2), "JPEG")
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "cut.jpg").write_bytes(jpg[:len(jpg) // 2])
    (tmp_path / "cut.png").write_bytes(good.read_bytes()[:60])
    (tmp_path / "noise.png").write_bytes(np.random.default_rng(0).bytes(500))
    (tmp_path / "bomb.png").write_bytes(patch_size(good.read_bytes(), "PNG", 100000, 100000))
    (tmp_path / "tiny.png").write_bytes(encode(pil_image("RGB", 2, 3, 0), "PNG"))
    (tmp_path / "dir.png").mkdir()
    cases = [(str(tmp_path / f), ("run", str(tmp_path / f))) for f in
             ("empty.png", "cut.jpg", "cut.png", "noise.png", "bomb.png", "tiny.png", "dir.png", "missing.png")]
    cases += [("--box", ("run", str(good), "--box", b)) for b in ("nan,0,10,10", "a,b,c,d", "10,10,5,20", "3,3,3,9")]
    cases += [(str(good), ("run", str(good), "--box", "100,100,120,120")),
              ("--margin", ("run", str(good), "--box", "1,1,20,20", "--margin", "0")),
              ("x" * 300, ("run", str(tmp_path / ("x" * 300 + ".png"))))]
    for named, args in cases:
        p = _cli(*args, "--landmarks", TINY[0], "--blendshapes", TINY[1], "--no-overlay")
        err = p.stderr.strip().splitlines()
        assert p.returncode == 2, (args, p.returncode, p.stderr[-600:])
        assert "Traceback" not in p.stderr and len(err) == 1 and err[0].startswith("error: "), (args, p.stderr)
        assert named in err[0], (args, err[0])
        count("CLI (subprocess)", "clear_error")
    p = _cli("run", str(good), "--landmarks", TINY[0], "--blendshapes", TINY[1], "--json", "--box=-4,2,30,40")
    assert p.returncode == 0 and len(json.loads(p.stdout)["blendshapes"]) == 52, p.stderr[-600:]
    count("CLI (subprocess)", "accepted")


def test_zz_report_counts(record_property):
    """Not a check: writes how many examples each category ran (docs/reliability.md uses it)."""
    out = Path(os.environ.get("BLENDBENCH_FUZZ_COUNTS", tempfile.gettempdir())) / "bb-fuzz-image-counts.json"
    out.write_text(json.dumps({**COUNTS, "image files by kind": dict(sorted(KINDS.items()))}, indent=1))
    record_property("fuzz_counts", COUNTS)
