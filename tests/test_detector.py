"""Face detector: anchors and box coding, composed training images, scoring, picture-level
detection with tiles, a tiny training step, and the export variants."""
import numpy as np
import pytest
import torch

from models.landmarks.renderer import egl_available

ok, why = egl_available()
needs_egl = pytest.mark.skipif(not ok, reason=f"EGL unavailable: {why}")


def test_network_contract_and_size():
    from models.detector.anchors import N_ANCHORS
    from models.detector.network import FaceDetector
    from models.training import count_params
    from models.registry import get_model
    spec = get_model("detector-tiny")
    assert spec.inputs[0].shape == (1, 128, 128, 3) and spec.channel_last
    assert [t.name for t in spec.outputs] == ["regressors", "classificators"]
    m = FaceDetector().eval()
    reg, cls = m(torch.rand(2, 128, 128, 3))
    assert reg.shape == (2, N_ANCHORS, 4) and cls.shape == (2, N_ANCHORS, 1)
    assert count_params(m) <= 300_000


def test_anchor_order_matches_the_network_maps():
    """A bias on one anchor slot of one 16x16 cell's classifier lights up the anchor at that cell's centre."""
    from models.detector.anchors import anchors
    from models.detector.network import FaceDetector
    m = FaceDetector().eval()
    with torch.no_grad():
        m.cls16.weight.zero_()
        m.cls16.bias.zero_()
        m.cls8.weight.zero_()
        m.cls8.bias.fill_(-10)
        m.cls16.bias[1] = 5.0
    _, cls = m(torch.rand(1, 128, 128, 3))
    on = np.nonzero(cls[0, :, 0].detach().numpy() > 1)[0]
    a = anchors()
    assert len(on) == 256 and np.allclose(a[on, 2], a[1, 2])       # slot 1 of every cell


def test_encode_decode_and_match_roundtrip():
    from models.detector.anchors import anchors, decode, match
    gt = np.array([[0.2, 0.3, 0.35, 0.46], [0.5, 0.1, 0.95, 0.6]], np.float32)
    label, target = match(gt)
    assert (label == 1).sum() >= 2
    boxes = decode(target[None])[0]
    pos = label == 1
    from models.detector.anchors import iou
    assert iou(boxes[pos], gt).max(1).min() > 0.999
    assert anchors().shape == (896, 3)


def test_nms_keeps_one_box_per_face():
    from models.detector.anchors import nms, weighted_boxes
    b = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], np.float32)
    s = np.array([0.9, 0.8, 0.7], np.float32)
    keep = nms(b, s, 0.3)
    assert keep.tolist() == [0, 2]
    w = weighted_boxes(b, s, keep, 0.3)
    assert 0 < w[0, 0] < 1 and np.allclose(w[1], b[2])


def _perfect_outputs(es):
    from models.detector.anchors import SIZE, match
    regs, clss = [], []
    for gt in es.extra["boxes"]:
        label, target = match(np.asarray(gt).reshape(-1, 4) / SIZE)
        regs.append(target)
        clss.append(np.where(label == 1, 8.0, -8.0)[:, None])
    return {"regressors": np.stack(regs), "classificators": np.stack(clss).astype(np.float32)}


def test_score_perfect_and_empty():
    from models.detector.task import score
    from models.registry import EvalSet
    boxes = [np.array([[10, 10, 40, 44]], np.float32), np.array([[60, 20, 100, 70], [5, 80, 30, 110]], np.float32)]
    es = EvalSet(inputs={"image": np.zeros((2, 128, 128, 3), np.float32)}, extra={"boxes": boxes})
    s = score(_perfect_outputs(es), es)
    assert s["ap"] > 0.99 and s["recall"] == 1.0 and s["precision"] == 1.0 and s["avg"] < 1.0
    none = {"regressors": np.zeros((2, 896, 4), np.float32), "classificators": np.full((2, 896, 1), -9, np.float32)}
    z = score(none, es)
    assert z["ap"] == 0.0 and z["recall"] == 0.0 and z["avg"] == 100.0


def test_detect_faces_maps_tiles_back_to_the_picture():
    """A fake model that finds a face wherever the view shows bright pixels: a small bright square in a
    large picture is found (through a tile) at its own place."""
    from doubles import bright_square_detector as run
    from models.detector.detect import detect_faces, views
    img = np.zeros((600, 800, 3), np.uint8)
    img[400:430, 500:530] = 255
    assert len(views(600, 800)) > 1
    faces = detect_faces(img, max_faces=3, run=run)
    assert len(faces) == 1
    x0, y0, x1, y1 = faces[0].box
    assert abs(x0 - 500) < 4 and abs(y0 - 400) < 4 and abs(x1 - 530) < 4 and abs(y1 - 430) < 4
    assert detect_faces(np.zeros((100, 100, 3), np.uint8), run=run) == []
    # the mirrored views map back anchor by anchor: averaged with them, the box stays where it was
    (alone,) = detect_faces(img, max_faces=3, run=run, flip=False)
    assert np.allclose(alone.box, faces[0].box, atol=1.0)


def test_detector_loss_falls_on_a_fixed_batch():
    from models.detector.data import FacePool, training_batch
    from models.detector.network import FaceDetector
    from models.detector.train import detector_loss
    from models.landmarks.appearance import LookConfig
    from tiny_models import TINY_DETECTOR
    rng = np.random.default_rng(0)
    # synthetic "heads": bright discs with a landmark-like extent, enough to exercise composition and loss
    imgs, alphas, lms = [], [], []
    for k in range(4):
        img = np.full((256, 256, 3), 200 - 30 * k, np.uint8)
        a = np.zeros((256, 256), np.uint8)
        import cv2
        cv2.circle(a, (128, 128), 60, 255, -1)
        t = np.linspace(0, 2 * np.pi, 478)
        lm = np.stack([128 + 55 * np.cos(t), 128 + 55 * np.sin(t), np.zeros_like(t)], 1).astype(np.float32)
        imgs.append(img), alphas.append(a), lms.append(lm)
    pool = FacePool(imgs, alphas, lms)
    x, lab, tgt = training_batch(pool, 8, rng, LookConfig(blur_p=0, noise_p=0, jpeg_p=0, color_p=0, gray_p=0))
    assert x.shape == (8, 128, 128, 3) and lab.shape == (8, 896) and tgt.shape == (8, 896, 4)
    assert (lab == 1).any()
    torch.manual_seed(0)
    m = FaceDetector(TINY_DETECTOR).train()
    opt = torch.optim.Adam(m.parameters(), 3e-3)
    losses = []
    for _ in range(30):
        reg, cls = m(x)
        loss = detector_loss(reg, cls, lab, tgt, 1.0)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:3]), losses


@needs_egl
def test_composed_heldout_images_and_export_variants(tmp_path):
    from models.detector.task import make_eval_set, score
    from models.registry import get_model, load_model
    from quantization.export import export_all
    es = make_eval_set(6, 0, False)
    assert es.inputs["image"].shape == (6, 128, 128, 3)
    assert all(((b >= 0) & (b <= 128)).all() for b in es.extra["boxes"])
    assert sum(len(b) for b in es.extra["boxes"]) > 3
    from models.detector.task import predict
    s = score(predict(load_model("detector-tiny"), es.inputs["image"]), es)
    assert {"ap", "recall", "precision", "avg"} <= set(s)
    m = export_all(tmp_path, [get_model("detector-tiny")], calib_n=4, calib_seed=0, method="minmax",
                   variants="onnx.fp32,tflite.int8-static", progress=False)
    assert {e["name"] for e in m["variants"]} == {"detector-tiny.onnx.fp32", "detector-tiny.tflite.int8-static"}
    # int8-static: every convolution int8 but the stem on the input and the output head's (int8 weights, float
    # activations); a stride-2 block's PAD after a float residual ADD does not make its depthwise conv a stem
    (ops,) = [e["op_counts"] for e in m["variants"] if e["format"] == "tflite"]
    assert ops["CONV_2D"] == 1 and "DEPTHWISE_CONV_2D" not in ops and ops["DEPTHWISE_CONV_2D[int8]"] >= 1


def test_mediapipe_boxes_reencoded_in_our_convention(tmp_path):
    from harness.pipeline.detect import MP_BOX_RAISE, MP_BOX_SCALE, mediapipe_to_offsets
    from models.detector.anchors import SIZE, anchors, decode
    a = anchors()
    reg = np.zeros((1, 896, 16), np.float32)
    reg[0, :, :2] = (np.array([0.4, 0.6]) - a[:, :2]) * SIZE     # every anchor says: centre (0.4, 0.6), side 0.25
    reg[0, :, 2:4] = 0.25 * SIZE
    box = decode(mediapipe_to_offsets(reg))[0, 123]
    side = 0.25 * MP_BOX_SCALE
    assert np.allclose(box, [0.4 - side / 2, 0.6 - MP_BOX_RAISE * 0.25 - side / 2,
                             0.4 + side / 2, 0.6 - MP_BOX_RAISE * 0.25 + side / 2], atol=1e-5)
    from harness.imports.baselines import detector_path
    from models.errors import BadInput
    with pytest.raises(BadInput, match="fetch-baselines"):
        detector_path(tmp_path)


def test_mediapipe_fallback_detector_loads_from_the_fetched_bundle_and_finds_the_astronaut():
    # `blendbench run --detector mediapipe`: the file comes out of the wheel setup-runtimes fetched (sha256 checked)
    from skimage import data

    from harness.imports.baselines import detector_path
    from harness.pipeline.detect import DetectorStage
    assert detector_path().is_file()
    faces = DetectorStage("mediapipe", "litert")(data.astronaut(), max_faces=3)
    assert faces and faces[0].score > 0.5
    x0, y0, x1, y1 = faces[0].box                       # her face: about x 160-260, y 60-190 of 512 x 512
    assert 120 < (x0 + x1) / 2 < 300 and 40 < (y0 + y1) / 2 < 220


def test_picture_scores_and_threshold_on_fake_detections():
    from models.detector.detect import Detection
    from models.detector.photos import count_matches, picture_threshold, scores_at
    gt = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], np.float32)
    dets = [Detection((0, 0, 10, 10), 0.9), Detection((0.5, 0, 10, 10), 0.8),       # one face found twice
            Detection((20, 20, 30, 31), 0.55), Detection((50, 50, 60, 60), 0.5)]     # the other, and a false one
    assert count_matches(dets, gt, 0.85) == (1, 0, 1)
    assert count_matches(dets, gt, 0.5) == (2, 2, 0)
    shots = [(None, gt)]
    s = scores_at([dets], shots, 0.55)
    assert (s["tp"], s["fp"], s["missed"], s["recall"], s["precision"]) == (2, 1, 0, 1.0, 0.667)
    assert picture_threshold([dets], shots) == 0.825          # first grid step above the duplicate's 0.8


def test_fine_tiles_only_for_large_pictures():
    from models.detector.detect import FINE, FINE_FROM, LEVELS, picture_levels, views
    assert picture_levels(512, 512) == LEVELS and picture_levels(860, 1280) == FINE
    assert picture_levels(FINE_FROM - 1, 100) == LEVELS and picture_levels(100, FINE_FROM) == FINE
    assert len(views(512, 512, picture_levels(512, 512))) == 10 and len(views(860, 1280, FINE)) > 50
