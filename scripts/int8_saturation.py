"""Does ONNX Runtime's int8 kernel on this CPU saturate? The landmark ONNX int8-static file built three ways.

    python scripts/int8_saturation.py [--n 64] [--model landmarks]

One calibration set (256 renders, seed 0, min/max), three builds: 8-bit s8 weights (the build before session 14),
7-bit weights (``reduce_range``, the build now), u8 activations x u8 weights. Each runs on ONNX Runtime, 1 thread,
on the held-out test renders next to torch fp32: ΔMNE (pp), p99 and max point error (px). On x86 without VNNI
(AVX2 only) ONNX Runtime computes u8 x s8 products with VPMADDUBSW, whose pairwise int16 sums saturate when the
weights use all 8 bits (255 * 127 * 2 > 32767); with VNNI (VPDPBUSD, int32 sums) or 7-bit weights they cannot.
"""
from __future__ import annotations

import argparse
from unittest import mock

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--model", default="landmarks")
    a = ap.parse_args()
    import onnxruntime as ort
    import onnxruntime.quantization as oq
    import torch

    from harness.machine import machine_info, machine_line
    from models.registry import get_model, load_model
    from quantization import export_onnx
    from quantization.calibration import CalibrationConfig, calibration_samples
    from quantization.variants import ExportJob
    torch.set_num_threads(1)
    spec, module = get_model(a.model), load_model(a.model).eval()
    calib = CalibrationConfig(256, 0, "minmax")
    job = ExportJob(spec, module, calib, calibration_samples(spec, calib))
    es = spec.eval_set(a.n, 0, False)
    x = es.inputs[spec.inputs[0].name]
    out_name = spec.outputs[0].name
    with torch.no_grad():
        ref = module(torch.from_numpy(x))
    ref = np.asarray((ref[0] if isinstance(ref, (tuple, list)) else ref)).reshape(len(x), -1, 3)
    base = spec.score({out_name: ref}, es)["avg"]
    print(f"{machine_line(machine_info())}; ONNX Runtime {ort.__version__}; {a.model}, n = {a.n}")
    builds = [("8-bit s8 weights (before session 14)", {"reduce_range": False}),
              ("7-bit s8 weights (reduce_range, the build now)", {}),
              ("u8 activations x 8-bit u8 weights", {"reduce_range": False, "activation_type": oq.QuantType.QUInt8,
                                                "weight_type": oq.QuantType.QUInt8})]
    orig = oq.quantize_static
    for name, kw in builds:
        with mock.patch.object(oq, "quantize_static", lambda *p, kw=kw, **k: orig(*p, **{**k, **kw})):
            blob = export_onnx.int8_static(job)
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        s = ort.InferenceSession(blob, so, providers=["CPUExecutionProvider"])
        feed = s.get_inputs()[0].name
        out = np.concatenate([s.run(None, {feed: x[i:i + 1]})[0] for i in range(len(x))]).reshape(ref.shape)
        d = np.linalg.norm(out[..., :2] - ref[..., :2], axis=-1)
        r = spec.score({out_name: out}, es)["avg"]
        print(f"  {name}: ΔMNE {r - base:+.3f} pp, point error p99 {np.percentile(d, 99):.2f} px, "
              f"max {d.max():.2f} px")


if __name__ == "__main__":
    main()
