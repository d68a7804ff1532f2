"""`blendbench run`'s default path: the shipped files, the lean LiteRT engine, the one-pass detector search, the
MediaPipe comparison's side of it. Tiny inputs; no export here (the cache logic is checked on stand-in files)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from doubles import bright_square_detector


def test_numpy_rotation_and_mirror_twins_match_the_torch_and_scipy_ones():
    import torch
    from scipy.spatial import cKDTree

    from harness.pipeline.face import rotation_6d_numpy
    from models.blendshapes.mixer import rotation_from_6d
    from models.face.topology import canonical_mesh
    from models.landmarks.mirror import twin_index
    r6 = np.random.default_rng(0).normal(size=(5, 6)).astype(np.float32)
    ref = rotation_from_6d(torch.from_numpy(r6)).numpy()
    for a, b in zip(r6, ref):
        assert np.abs(rotation_6d_numpy(a) - b).max() < 1e-5
    v = canonical_mesh()[0]
    assert np.array_equal(twin_index(), cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0], v.dtype))[1])


def test_greedy_nms_and_decode_at_match_the_loop_versions():
    from models.detector.anchors import decode, decode_at, greedy_nms, nms
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 100, (60, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 30, (60, 2))], 1).astype(np.float32)
    scores = rng.uniform(0, 1, 60).astype(np.float32)
    assert np.array_equal(greedy_nms(boxes, scores, 0.3, 7), nms(boxes, scores, 0.3, 7))
    group = rng.integers(0, 3, 60)
    got = set(greedy_nms(boxes, scores, 0.3, 4, group=group).tolist())
    want = set()
    for g in range(3):
        idx = np.nonzero(group == g)[0]
        want |= set(idx[nms(boxes[idx], scores[idx], 0.3, 4)].tolist())
    assert got == want
    reg = rng.normal(size=(896, 4)).astype(np.float32)
    idx = rng.choice(896, 20, replace=False)
    assert np.allclose(decode_at(reg[idx], idx), decode(reg)[idx], atol=1e-6)


def test_one_detector_pass_when_the_faces_are_large_tiles_when_they_may_be_small():
    from models.detector.detect import detect_faces
    small_pic = np.zeros((240, 300, 3), np.uint8)
    small_pic[60:160, 100:200] = 255
    search = {}
    (face,) = detect_faces(small_pic, 1, bright_square_detector, search=search)
    assert search["views"] == 1 and not search["tiled"] and "< 320 px" in search["why"]
    big = np.zeros((600, 800, 3), np.uint8)
    big[100:400, 200:500] = 255                       # a large face: the whole view finds it, no tiles
    search = {}
    (face,) = detect_faces(big, 1, bright_square_detector, search=search)
    assert search["views"] == 1 and search["detector_calls"] == 2 and "found the 1 face" in search["why"]
    assert abs(face.box[0] - 200) < 6 and abs(face.box[2] - 500) < 6
    tiny = np.zeros((600, 800, 3), np.uint8)
    tiny[400:430, 500:530] = 255                      # ~5 px of the whole view: tiled, found at its place
    search = {}
    (face,) = detect_faces(tiny, 3, bright_square_detector, search=search)
    assert search["tiled"] and search["views"] > 1 and search["why"].startswith("tiled")
    assert abs(face.box[0] - 500) < 4 and abs(face.box[3] - 430) < 4


def test_recommended_variant_is_the_fastest_ok_litert_row_of_the_last_run(tmp_path):
    from harness.history.store import History
    from harness.pipeline.shipped import recommended
    assert recommended(tmp_path / "none.sqlite")["landmarks"][0] == "fp32"
    rows = [{"model": "landmarks", "variant": v, "format": "tflite", "precision": v, "backend": b, "threads": 1,
             "status": st, "p90_ms": p, "p50_ms": p} for v, b, st, p in
            (("fp32", "litert", "ok", 3.0), ("fp16", "litert", "ok", 2.5), ("int8-static", "litert", "failed", 1.0),
             ("int8-dynamic", "onnxruntime", "ok", 0.5))]
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        h.store_run({"run_id": "r1", "created": "2026-12-22T00:00:00+00:00", "mode": "quick", "rows": rows,
                     "machine": {"isa": "avx2"}})
    got = recommended(db)
    assert got["landmarks"][0] == "fp16" and "r1" in got["landmarks"][1]
    assert got["detector"][0] == "fp32" and "no ok litert" in got["detector"][1]


def test_a_cached_file_is_used_only_while_it_and_its_checkpoint_are_unchanged(tmp_path):
    from harness.pipeline.shipped import _cached, run_key
    from quantization.manifest import sha256_file
    (tmp_path / "m").mkdir()
    art, ckpt = tmp_path / "m" / "f.tflite", tmp_path / "w.pt"
    art.write_bytes(b"model")
    ckpt.write_bytes(b"weights")
    key = run_key("detector")
    entry = {"name": "detector.tflite.fp32", "path": "m/f.tflite", "sha256": sha256_file(art),
             "source_checkpoint": str(ckpt), "source_checkpoint_sha256": sha256_file(ckpt), "run_key": key}
    (tmp_path / "manifest.json").write_text(json.dumps({"variants": [entry]}))
    assert _cached(tmp_path, "detector.tflite.fp32", key)["path"] == "m/f.tflite"
    assert _cached(tmp_path, "detector.tflite.fp32", "another key") is None
    ckpt.write_bytes(b"new weights")                  # retrained: exported again
    assert _cached(tmp_path, "detector.tflite.fp32", key) is None


def test_the_lean_engine_maps_outputs_by_the_task_names():
    from harness.imports.baselines import detector_path
    from harness.pipeline.engine import LiteEngine
    pytest.importorskip("ai_edge_litert")
    from models.errors import BadInput
    try:
        path = detector_path()
    except BadInput as e:                             # MediaPipe's files not fetched
        assert os.environ.get("CI") != "true", f"under CI setup-runtimes fetches MediaPipe's files: {e}"
        pytest.skip(str(e))
    e = LiteEngine(path, 1)
    x = np.zeros((2, 128, 128, 3), np.float32)
    outs = e(x)
    assert len(outs) == 2 and all(len(o) == 2 for o in outs)


def test_versus_mediapipe_says_skipped_without_its_side_environment(monkeypatch, tmp_path, capsys):
    from harness.cli import main
    from harness.runtimes import MEDIAPIPE
    monkeypatch.setenv("BLENDBENCH_RUNTIMES_DIR", str(tmp_path / "none"))
    assert not MEDIAPIPE.ready()
    pic = tmp_path / "p.png"
    from PIL import Image
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(pic)
    monkeypatch.setenv("CI", "")
    assert main(["versus-mediapipe", str(pic)]) == 0
    assert capsys.readouterr().out.startswith("skipped: the mediapipe side environment")
    monkeypatch.setenv("CI", "true")
    assert main(["versus-mediapipe", str(pic)]) == 1
    assert main(["versus-mediapipe", str(tmp_path / "missing.png")]) == 2
