"""Landmark model: contract, export-friendly ops, a tiny training run that lowers the loss and resumes."""
import numpy as np
import pytest
import torch

from models.landmarks.renderer import egl_available

ok, why = egl_available()
needs_egl = pytest.mark.skipif(not ok, reason=f"EGL unavailable: {why}")


def test_contract_and_output_range():
    from models.registry import get_model, load_model
    spec = get_model("landmarks-tiny")
    assert [t.name for t in spec.inputs] == ["image"] and spec.inputs[0].shape == (1, 256, 256, 3)
    assert [t.name for t in spec.outputs] == ["landmarks"] and spec.outputs[0].shape == (1, 478, 3)
    assert spec.channel_last
    m = load_model("landmarks-tiny")
    (y,) = m(torch.rand(2, 256, 256, 3))
    assert y.shape == (2, 478, 3)
    assert ((y[..., :2] > 0) & (y[..., :2] < 256)).all()      # starts near the crop centre


def test_only_export_friendly_modules():
    from torch import nn

    from models.landmarks.network import LandmarkNet
    allowed = (nn.Conv2d, nn.BatchNorm2d, nn.ReLU6, nn.Sequential)
    names = {type(m).__name__ for m in LandmarkNet().modules()}
    assert all(isinstance(m, allowed) or type(m).__name__ in ("LandmarkNet", "InvertedResidual")
               for m in LandmarkNet().modules()), names


def test_flops_and_params_reported():
    from models.landmarks.network import LandmarkConfig, LandmarkNet, flops
    from models.training import count_params
    m = LandmarkNet(LandmarkConfig())
    assert 0.5e6 < count_params(m) < 3e6
    assert 50e6 < flops(m) < 400e6


@needs_egl
def test_tiny_training_lowers_loss_and_resumes(tmp_path):
    from tiny_models import TINY_LANDMARKS as TINY
    from models.landmarks.train import LandmarkTrainConfig, ShardCache, ensure_shards, train
    cfg = LandmarkTrainConfig(model=TINY, steps=12, batch=4, lr=3e-3, warmup=1, shards=1, shard_size=8,
                              eval_every=12, eval_n=2, ckpt_every=6, data_dir=str(tmp_path / "shards"))
    paths = ensure_shards(cfg, log=lambda *_: None)
    cache = ShardCache(paths)
    assert len(cache) == 8
    img, lm = cache.image(0)
    assert img.shape == (256, 256, 3) and lm.shape == (478, 3)
    from models.landmarks.appearance import LookConfig
    from models.landmarks.tracking import TRACK_RADIUS
    _, y = cache.batch(6, np.random.default_rng(0), LookConfig(), p_tracked=1.0)     # tracked crops only
    c = y[..., :2].mean(1, keepdim=True)
    radius = (y[..., :2] - c).norm(dim=-1).pow(2).mean(1).sqrt()
    assert (c - 128).abs().max() < 8 and ((radius / TRACK_RADIUS - 1).abs() < 0.15).all()
    cfg.p_tracked = 0.5
    out = tmp_path / "lm.ckpt"
    res = train(cfg, out, progress=False, log=lambda *_: None)
    assert res["step"] == 12 and out.is_file()
    assert res["evals"] and {"lips", "eyes", "avg"} <= set(res["evals"][-1])
    cfg.steps = 14
    res2 = train(cfg, out, progress=False, log=lambda *_: None)
    assert res2["step"] == 14
    from models.landmarks.train import SHIPPED_FIELDS
    from models.training import export_weights
    meta = export_weights(out, tmp_path / "lm.pt", keep=SHIPPED_FIELDS)     # the shipped file keeps the stage record for the card
    assert [(x["from_step"], x["to_step"]) for x in meta["stages"]] == [(0, 12), (12, 14)]
    assert "--model landmarks" in meta["stages"][1]["command"] and "--set p_tracked=0.5" in meta["stages"][1]["command"]


@needs_egl
def test_loss_falls_on_a_fixed_batch():
    from models.landmarks.task import render_set
    from tiny_models import TINY_LANDMARKS as TINY
    from models.landmarks.network import LandmarkNet
    from models.landmarks.train import landmark_loss
    torch.manual_seed(0)
    x, y = render_set(4, 123, augment=False)
    x, y = torch.from_numpy(x), torch.from_numpy(y)
    m = LandmarkNet(TINY).train()
    opt = torch.optim.Adam(m.parameters(), 3e-3)
    losses = []
    for _ in range(25):
        loss = landmark_loss(m(x)[0], y, 0.1)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3]), losses


def test_aperture_term_sees_a_half_open_blink():
    """A lid pair predicted 4 px too open costs little as points and the full 4 px as an opening."""
    from models.face.topology import APERTURE_PAIRS, LEFT_EYE_OUTER, RIGHT_EYE_OUTER
    from models.landmarks.train import aperture_error, landmark_loss
    true = torch.zeros(1, 478, 3)
    true[0, LEFT_EYE_OUTER, 0], true[0, RIGHT_EYE_OUTER, 0] = 100.0, 0.0           # IOD 100 px
    pred = true.clone()
    (up, lo), = APERTURE_PAIRS["eyes"][2:3]
    pred[0, up, 1] -= 2.0
    pred[0, lo, 1] += 2.0                                                           # each lid 2 px off: gap 4 px
    err = aperture_error(pred, true, torch.tensor([100.0]))
    assert err.shape == (1, 17) and abs(float(err[0, 2]) - 0.04) < 1e-6 and float(err.sum()) == float(err[0, 2])
    plain, with_term = landmark_loss(pred, true, 0.1), landmark_loss(pred, true, 0.1, 2.0)
    assert "aperture" not in plain and abs(float(with_term["loss"] - plain["loss"]) - 2.0 * 0.04 / 17) < 1e-6


@needs_egl
def test_int8_static_tflite_keeps_the_pixel_head_float(tmp_path):
    """The head conv has the pixel scale folded in: int8 activations there would be a 1-pixel grid."""
    from models.registry import get_model
    from quantization.export import export_all
    from quantization.export_tflite import head_tensors
    m = export_all(tmp_path, [get_model("landmarks-tiny")], calib_n=8, calib_seed=0, method="minmax",
                   variants="tflite.fp32,tflite.int8-static,onnx.int8-static", progress=False)
    by = {e["precision"]: e for e in m["variants"] if e["format"] == "tflite"}
    heads = head_tensors((tmp_path / by["fp32"]["path"]).read_bytes())
    assert len(heads) == 1 and "Conv2d_fc" in heads[0]
    assert by["int8-static"]["op_counts"]["CONV_2D[float32,int8]"] == 1
    ops = by["int8-static"]["op_counts"]
    assert ops["DEPTHWISE_CONV_2D[int8]"] >= 1
    # residual PADs between int8 convs stay int8 (the tiny net's residual ADDs take the float stem's output)
    assert ops["PAD[int8]"] >= 1 and ops["QUANTIZE"] == ops["DEQUANTIZE[int8]"] <= 2
    # the stem conv on the padded input stays float, so XNNPACK folds that PAD into it
    from quantization.export_tflite import stem_convs
    (stem,) = stem_convs((tmp_path / by["fp32"]["path"]).read_bytes())
    assert "Conv2d_0" in stem and ops["CONV_2D"] == 1 and ops["PAD"] == 1
    # ONNX QDQ: ReLU6 (Clip) folded into the int8 convs; the head conv gets int8 weights, float output
    import onnx
    (entry,) = [e for e in m["variants"] if e["format"] == "onnx"]
    g = onnx.load(str(tmp_path / entry["path"])).graph
    assert "Clip" not in entry["op_counts"]
    producer = {o: n for n in g.node for o in n.output}
    (head,) = [n for n in g.node if n.name == "/fc/Conv"]
    assert producer[head.input[1]].op_type == "DequantizeLinear"
    assert not [n for n in g.node if head.output[0] in n.input and n.op_type == "QuantizeLinear"]   # float out


@needs_egl
def test_shipped_weights_reproduce_the_card():
    import json

    from models.landmarks.task import make_eval_set, predict, score
    from models.landmarks.task import WEIGHTS_DIR
    from models.registry import load_model
    card = json.loads((WEIGHTS_DIR / "landmarks.json").read_text())
    es = make_eval_set(32, card["eval"]["seed"], False)
    got = score({"landmarks": predict(load_model("landmarks"), es.inputs["image"])}, es)
    assert abs(got["avg"] - card["metrics"]["mne_clean"]["avg"]) < 0.5, (got, card["metrics"]["mne_clean"])
