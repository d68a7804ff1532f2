"""Does ONNX Runtime's int8 kernel on this CPU saturate? The ONNX int8-static files built three ways, validated.

    python research/int8_saturation.py [--models blendshapes,landmarks,detector] [--n 256] [--out reports/int8_saturation]

Three builds of each model's ``onnx.int8-static`` file (the calibration of ``blendbench export``: 256 samples,
seed 0, min/max): 8-bit s8 weights (the earlier build), 7-bit s8 weights (``reduce_range``, the build ``blendbench
export`` makes), u8 activations x 8-bit u8 weights. Each is validated as the nightly does (``blendbench
validate DIR --backends onnxruntime``: torch fp32 beside it on ``n`` held-out samples, clean and noisy, seed 7).
On x86 without VNNI (AVX2 only) ONNX Runtime computes u8 x s8 products with VPMADDUBSW, whose pairwise int16
sums saturate when the weights use all 8 bits (255 * 127 * 2 > 32767); with VNNI (VPDPBUSD, int32 sums) or
7-bit weights (255 * 64 * 2 = 32640) they cannot.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from unittest import mock


def builds():
    import onnxruntime.quantization as oq
    return {"8-bit s8 weights (the earlier build)": {"reduce_range": False},
            "7-bit s8 weights (reduce_range, the current build)": {},
            "u8 activations x 8-bit u8 weights": {"reduce_range": False, "activation_type": oq.QuantType.QUInt8,
                                                  "weight_type": oq.QuantType.QUInt8}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="blendshapes,landmarks,detector")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--out", type=Path, default=Path("reports/int8_saturation"))
    a = ap.parse_args()
    import onnxruntime as ort
    import onnxruntime.quantization as oq

    from harness.machine import machine_info, machine_line
    from harness.gate.validate import limiting_text, validate_dir
    from quantization.export import export_all
    models = a.models.split(",")
    orig = oq.quantize_static
    rows = []
    for name, kw in builds().items():
        with tempfile.TemporaryDirectory() as d, \
                mock.patch.object(oq, "quantize_static", lambda *p, kw=kw, **k: orig(*p, **{**k, **kw})):
            export_all(d, models, variants="onnx.int8-static", progress=False)
            res = validate_dir(d, n=a.n, backends=["onnxruntime"])
        for e in res["variants"]:
            if e["format"] == "onnx":
                rows.append({"build": name, "variant": e["name"], "dmne_clean": e["dmne_clean"],
                             "dmne_noisy": e["dmne_noisy"], "closest": limiting_text(e), "passed": e["passed"]})
    head = f"{machine_line(machine_info())}; ONNX Runtime {ort.__version__}; n = {a.n} per set, seed 7"
    lines = [f"# ONNX int8-static builds (`python research/int8_saturation.py --n {a.n}`)", "", head, "",
             "| build | variant | ΔMNE clean / noisy | closest to its bound | result |", "|---|---|---:|---|---|"]
    lines += [f"| {r['build']} | {r['variant']} | {r['dmne_clean']:+.3f} / {r['dmne_noisy']:+.3f} | {r['closest']} | "
              f"{'PASS' if r['passed'] else 'FAIL'} |" for r in rows]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps({"machine": machine_info(), "n": a.n, "rows": rows}, indent=1))
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
