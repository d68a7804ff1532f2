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
``--box`` / ``--margin``, the full pipeline on accepted files and the CLI: ``test_fuzz_boxes.py``; the
generators and counts both use: ``image_cases.py``. The last test here writes the counts of both.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from image_cases import (COUNTS, FUZZ, KINDS, SUFFIX, cv2_image, encode, image_files, load_and_crop, outcome,
                         patch_size, pil_image)

from models.errors import BadInput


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


def test_zz_report_counts(record_property):
    """Not a check: writes how many examples each category ran (docs/reliability.md uses it)."""
    out = Path(os.environ.get("BLENDBENCH_FUZZ_COUNTS", tempfile.gettempdir())) / "bb-fuzz-image-counts.json"
    out.write_text(json.dumps({**COUNTS, "image files by kind": dict(sorted(KINDS.items()))}, indent=1))
    record_property("fuzz_counts", COUNTS)
