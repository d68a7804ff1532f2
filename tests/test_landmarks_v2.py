"""Landmark model v2: the landmark task's contract, a TFLite export, a training that resumes from its checkpoint."""
import dataclasses

import numpy as np
import pytest
import torch

from models.landmarks.network_v2 import CANDIDATES, LandmarkNetV2, LandmarkV2Config, build_network
from models.landmarks.renderer import egl_available

ok, why = egl_available()
needs_egl = pytest.mark.skipif(not ok, reason=f"EGL unavailable: {why}")

# one fused stage, one depthwise stage, an 8x8 map after them (as the real layouts, far narrower)
TINY_V2 = LandmarkV2Config(stem=16, head_channels=16, blocks=(("fused", 1, 16, 1, 4), ("mb", 2, 32, 2, 4)))


def test_registered_contract_and_v1_untouched():
    from models.landmarks.network import LandmarkConfig, LandmarkNet
    from models.registry import get_model
    sp = get_model("landmarks-v2")
    assert sp.task == "landmarks" and [t.name for t in sp.inputs] == ["image"] and sp.outputs[0].shape == (1, 478, 3)
    assert sp.outputs == get_model("landmarks").outputs and sp.channel_last
    torch.manual_seed(0)
    m = build_network(TINY_V2).eval()
    assert isinstance(m, LandmarkNetV2) and type(build_network(LandmarkConfig())) is LandmarkNet
    with torch.no_grad():
        (y,) = m(torch.rand(2, 256, 256, 3))
    assert y.shape == (2, 478, 3) and torch.isfinite(y).all()
    assert (y[..., :2] - 128).abs().max() < 16        # an untrained head sits at the crop centre
    cfg = LandmarkV2Config()                          # the chosen layout: channels fill XNNPACK's int8 tiles
    assert cfg.stem % 16 == 0 and cfg.head_channels % 16 == 0 and all(b[2] % 16 == 0 for b in cfg.blocks)
    assert LandmarkV2Config.from_dict(cfg.to_dict()) == cfg and set(CANDIDATES) >= {"fused2"}
    with pytest.raises(ValueError, match="8x8"):
        LandmarkNetV2(LandmarkV2Config(blocks=(("fused", 1, 16, 1, 2),)))


def test_fused_blocks_are_full_convolutions():
    def convs(cfg):
        return [c for c in LandmarkNetV2(cfg).features.modules() if isinstance(c, torch.nn.Conv2d)]
    chosen = convs(LandmarkV2Config())
    assert all(c.groups == 1 for c in chosen)                          # fused to the end: no depthwise
    first_3x3 = [c for c in convs(LandmarkV2Config.candidate("fused2")) if c.kernel_size == (3, 3)]
    assert all(c.groups == 1 for c in first_3x3[:3])                   # stem + the fused stages: full convolutions
    assert any(c.groups == c.in_channels > 1 for c in first_3x3)       # depthwise from the later stages on


def test_exports_to_tflite(tmp_path):
    """The TFLite fp32 file of a tiny v2 (saved weights) gives the torch module's landmarks."""
    from ai_edge_litert.interpreter import Interpreter
    from models.landmarks.task import spec
    from quantization.export import export_all
    from quantization.export_tflite import op_counts
    rng = np.random.default_rng(0)
    sp = dataclasses.replace(
        spec("landmarks-v2-test", lambda: LandmarkNetV2(TINY_V2), None, "tiny v2 for tests"),
        calibration=lambda n, seed: {"image": rng.random((n, 256, 256, 3), dtype=np.float32)})
    torch.manual_seed(1)
    net = sp.build().eval()
    torch.save({"model": net.state_dict()}, tmp_path / "w.pt")
    m = export_all(tmp_path / "a", [sp], checkpoint=tmp_path / "w.pt", calib_n=2, variants="tflite.fp32",
                   progress=False)
    (entry,) = m["variants"]
    data = (tmp_path / "a" / entry["path"]).read_bytes()
    ops = op_counts(data)
    assert any(k.startswith("DEPTHWISE_CONV_2D") for k in ops) and any(k.startswith("CONV_2D") for k in ops)
    it = Interpreter(model_content=data, num_threads=1)
    it.allocate_tensors()
    x = rng.random((1, 256, 256, 3), dtype=np.float32)
    it.set_tensor(it.get_input_details()[0]["index"], x)
    it.invoke()
    got = it.get_tensor(it.get_output_details()[0]["index"])
    with torch.no_grad():
        want = net(torch.from_numpy(x))[0].numpy()
    assert got.shape == (1, 478, 3) and np.abs(got - want).max() < 1e-2, np.abs(got - want).max()


@needs_egl
def test_training_resumes_from_its_checkpoint(tmp_path):
    from models.errors import BadInput
    from models.landmarks.train import train
    from models.landmarks.train_v2 import LandmarkV2TrainConfig
    from models.training import apply_overrides
    cfg = LandmarkV2TrainConfig(model=TINY_V2, steps=4, batch=2, warmup=1, shards=1, shard_size=4, eval_every=4,
                                eval_n=2, ckpt_every=2, max_minutes=0.0, look="plain", p_plain=0.0, wide_poses=False,
                                data_dir=str(tmp_path / "shards"))
    out = tmp_path / "v2.ckpt"
    logs = []
    res = train(cfg, out, progress=False, log=logs.append)
    assert res["step"] == 4 and out.is_file()
    ck = torch.load(out, map_location="cpu", weights_only=False)
    assert ck["config"]["model"]["arch"] == "v2" and "--model landmarks-v2" in ck["stages"][0]["command"]
    cfg.steps = 6
    res = train(cfg, out, progress=False, log=logs.append)
    assert res["step"] == 6 and any(f"resumed {out} at step 4" in m for m in logs)
    other = dataclasses.replace(cfg, model=dataclasses.replace(TINY_V2, head_channels=32))
    with pytest.raises(BadInput, match="different model config"):
        train(other, out, progress=False, log=logs.append)
    with pytest.raises(BadInput, match="unknown key"):
        apply_overrides(LandmarkV2TrainConfig(), {"model.width": "1.0"})


@needs_egl
def test_a_stop_signal_checkpoints_the_step_it_ends(tmp_path, monkeypatch):
    """kill PID pauses a background training: the loop checkpoints the step it is on and returns; nothing is lost
    to ckpt_every."""
    import os
    import signal

    import models.landmarks.train as lt
    from models.landmarks.train_v2 import LandmarkV2TrainConfig
    cfg = LandmarkV2TrainConfig(model=TINY_V2, steps=50, batch=2, warmup=1, shards=1, shard_size=4, eval_every=50,
                                eval_n=2, ckpt_every=50, max_minutes=0.0, look="plain", p_plain=0.0, wide_poses=False,
                                data_dir=str(tmp_path / "shards"))
    real, calls = lt.optimizer_step, []

    def step_then_signal(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*a, **k)
    monkeypatch.setattr(lt, "optimizer_step", step_then_signal)
    before = signal.getsignal(signal.SIGTERM)
    logs = []
    res = lt.train(cfg, tmp_path / "v2.ckpt", progress=False, log=logs.append)
    assert res["step"] == 3 and any("stopped at step 3" in m for m in logs)
    assert torch.load(tmp_path / "v2.ckpt", map_location="cpu", weights_only=False)["step"] == 3
    assert signal.getsignal(signal.SIGTERM) == before


def test_int8_static_pads_the_stems_output_in_int8(tmp_path):
    """The float stem's output is quantized before the PAD of the stride-2 fused conv after it, so XNNPACK folds
    that PAD into the int8 conv: the only float PAD left is the input's, folded into the float stem."""
    from models.landmarks.task import spec
    from quantization.export import export_all
    sp = spec("landmarks-v2-tiny", lambda: LandmarkNetV2(TINY_V2), None, "tiny v2")
    m = export_all(tmp_path, [sp], calib_n=2, variants="tflite.int8-static", progress=False)
    (entry,) = m["variants"]
    ops = entry["op_counts"]
    assert ops["PAD"] == 1 and ops["PAD[int8]"] >= 1 and ops["CONV_2D"] == 1, ops
