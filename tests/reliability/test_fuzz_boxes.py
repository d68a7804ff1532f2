"""``--box`` / ``--margin`` fuzzing (hypothesis) of ``blendbench run IMAGE --box ...``, then the full pipeline (tiny
registered models) on a handful of accepted files and the bad cases through the ``blendbench`` CLI in a subprocess
(see ``test_fuzz_images.py`` for the image files themselves; the counts of both land in one report)."""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from image_cases import (FUZZ, REPO, SUFFIX, TINY, count, cv2_image, encode, load_and_crop, outcome, patch_size,
                         pil_image)

from harness.pipeline import load_image
from models.errors import BadInput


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
    assert p.returncode == 0 and len(json.loads(p.stdout)[0]["blendshapes"]) == 52, p.stderr[-600:]
    count("CLI (subprocess)", "accepted")
