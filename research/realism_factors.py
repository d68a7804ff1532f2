"""Render-domain MNE per realism factor: held-out renders (the test split's seeds) with one factor on.

    python research/realism_factors.py [--weights A.pt --label a ...] [--n 48] [--split test|val]
                                      [--out reports/realism_factors] [--cache DIR]

Rows: the plain look (the card's domain) and each factor of ``LookConfig.FACTORS`` alone, plus all of them
and the wide poses (yaw +-75, pitch/roll +-45), on tracked crops with the camera artefacts; ``crop_out`` on
box crops with the crop jitter (one pass), beside the plain look on the same crops. Each model in one column:
what training on the factors did to the model's error on renders that have them. It does not say what each
factor did to real photos (``research/photo_agreement.py`` measures the models there; ``research/factor_ablation.py``
trains one model per factor and reads both). ``--split val`` scores the validation split's seeds (for choices).
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", action="append", default=[])
    ap.add_argument("--label", action="append", default=[])
    ap.add_argument("--n", type=int, default=48)
    ap.add_argument("--out", type=Path, default=Path("reports/realism_factors"))
    ap.add_argument("--split", choices=("test", "val"), default="test")
    ap.add_argument("--cache", type=Path, help="keep the rendered sets here (a later run with other weights reuses them)")
    a = ap.parse_args()
    import torch

    from models.landmarks.appearance import LookConfig
    from models.landmarks.task import EVAL_SEED_OFFSET, VAL_SEED_OFFSET, predict, render_set, score
    from models.landmarks.train import wide_engine
    from models.registry import EvalSet, load_model
    torch.set_num_threads(1)
    weights = a.weights or [None]
    labels = a.label or [Path(w).stem if w else "shipped" for w in weights]
    models = {lab: load_model("landmarks", w) for lab, w in zip(labels, weights)}
    seed = EVAL_SEED_OFFSET if a.split == "test" else VAL_SEED_OFFSET
    wide = wide_engine()
    rows = [("plain", dict(tracked=True)), *[(f, dict(tracked=True, look=LookConfig.preset("real", f)))
                                             for f in LookConfig.FACTORS if f != "crop_out"],
            ("all factors", dict(tracked=True, look=LookConfig.preset("real"))),
            ("wide poses", dict(tracked=True, engine=wide)),
            ("plain, box crop", dict(tracked=False)),
            ("crop_out, box crop", dict(tracked=False, look=LookConfig.preset("real", "crop_out")))]
    table = []
    for name, kw in rows:
        key = hashlib.sha256(repr((kw.get("look"), "engine" in kw)).encode()).hexdigest()[:8]   # a factor's settings
        cached = a.cache / f"{a.split}_{name.replace(' ', '_').replace(',', '')}_{a.n}_{key}.npz" if a.cache else None
        if cached and cached.is_file():
            with np.load(cached) as z:
                imgs, lms = z["imgs"].astype(np.float32) / 255, z["lms"]
        else:
            imgs, lms = render_set(a.n, seed, augment=True, **kw)
            if cached:
                cached.parent.mkdir(parents=True, exist_ok=True)
                np.savez(cached, imgs=np.round(imgs * 255).astype(np.uint8), lms=lms)
        es = EvalSet(inputs={"image": imgs}, extra={"landmarks": lms})
        r = {"factor": name, **{lab: score({"landmarks": predict(m, imgs)}, es)["avg"] for lab, m in models.items()}}
        table.append(r)
        print(r, flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps({"n": a.n, "split": a.split, "seed_offset": seed, "rows": table}, indent=1))
    lines = ["| renders with | " + " | ".join(f"{lab} MNE avg %" for lab in models) + " |",
             "|" + "---|" * (1 + len(models))]
    lines += [f"| {r['factor']} | " + " | ".join(f"{r[lab]:.2f}" for lab in models) + " |" for r in table]
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
