"""Error by head yaw, the labelled photos' protocol on renders: ours (one pass, mirror averaged) and MediaPipe's
landmark model on the same tracked crops.

    python research/pose_curve.py [--n 320] [--weights W.pt] [--out reports/pose_curve]

The issue's labelled photos failed worst on a three-quarter view with glasses (ours 16.6 %, MediaPipe's 7.7 %).
This measures the same failure on VALIDATION renders, where the truth is known: yaw +-75, pitch and roll +-45 deg
(the wide poses), two looks: the plain one, and the realism factors with glasses on every face. Each model reads
the same tracked crop (made from the true points perturbed as much as a first pass errs, as the card's sets): the
models at a pose given a good crop, not our crop convention (MediaPipe's model on our box crops reads 11.5 % where
it reads 5.3 % on the tracked ones, and our second-pass crop is sized for our model). Score: the 300-W
NME (51 inner points of the 68-point map, by the outer eye corners, ``models.landmarks.labelled.nme68``) against
the render's true points, binned by |yaw|. MediaPipe's figure includes where its own placement of the points
differs from ICT's (``research/definition_gap.py``) and our renders being off its domain; read its curve's shape
(how it grows with yaw) against ours, and the share of faces where ours is over 1.5 x MediaPipe's (the issue's
per-face bar).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

BINS = (0, 15, 30, 45, 60, 76)


def looks() -> dict:
    from models.landmarks.appearance import LookConfig
    glasses = LookConfig.preset("real", "light,background,hair,shadows,lashes")
    glasses.glasses_p = 1.0
    return {"plain": None, "realism factors + glasses": glasses}


def yaw_of(engine, n: int, seed: int) -> np.ndarray:
    """|yaw| in degrees of the faces ``render_set(n, seed, engine=engine)`` draws (the same generator draws)."""
    from models.landmarks.task import render_batch
    r = render_batch(n, seed, engine).rotation.numpy()
    return np.degrees(np.abs(np.arcsin(np.clip(-r[:, 2, 0], -1, 1))))    # R = Rz(roll) Ry(yaw) Rx(pitch)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=320, help="renders per look")
    ap.add_argument("--weights", help="landmark weights (default: shipped)")
    ap.add_argument("--out", type=Path, default=Path("reports/pose_curve"))
    a = ap.parse_args()
    import torch

    import photo_agreement as pa
    from models.landmarks.labelled import nme68, to68
    from models.landmarks.mirror import mirror_average
    from models.landmarks.task import VAL_SEED_OFFSET, predict, render_set
    from models.landmarks.train import wide_engine
    from models.registry import load_model
    torch.set_num_threads(2)
    _, mp = pa.mediapipe_models()
    model = load_model("landmarks", a.weights)
    ours = lambda x: predict(model, x)  # noqa: E731
    runs = {"ours": ours, "ours, mirror averaged": lambda x: mirror_average(ours, x),
            "MediaPipe": lambda x: np.stack([mp(x[i:i + 1]) for i in range(len(x))])}
    engine, seed = wide_engine(), VAL_SEED_OFFSET + 17
    yaw = yaw_of(engine, a.n, seed)
    doc = {"n": a.n, "split": "val", "seed": seed, "bins": BINS, "looks": {}}
    lines = ["| look | abs(yaw), deg | n | " + " | ".join(f"{k}, NME51 %" for k in runs) +
             " | share of faces: ours > 1.5 x MediaPipe (mirror averaged) |", "|---|---|---:|" + "---:|" * (len(runs) + 1)]
    for look_name, look in looks().items():
        imgs, lms = render_set(a.n, seed, augment=False, tracked=True, look=look, engine=engine)
        truth = to68(lms)
        nme = {k: nme68(to68(run(imgs)), truth) for k, run in runs.items()}
        rows = []
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            sel = (yaw >= lo) & (yaw < hi)
            if not sel.any():
                continue
            row = {"yaw": [lo, min(hi, 75)], "n": int(sel.sum()), **{k: float(v[sel].mean()) for k, v in nme.items()},
                   "over_1.5x": float((nme["ours"][sel] > 1.5 * nme["MediaPipe"][sel]).mean()),
                   "over_1.5x_mirror": float((nme["ours, mirror averaged"][sel] > 1.5 * nme["MediaPipe"][sel]).mean())}
            rows.append(row)
            lines.append(f"| {look_name} | {lo}-{min(hi, 75)} | {row['n']} | " + " | ".join(f"{row[k]:.2f}" for k in runs)
                         + f" | {100 * row['over_1.5x']:.0f} % ({100 * row['over_1.5x_mirror']:.0f} %) |")
            print(lines[-1], flush=True)
        doc["looks"][look_name] = {"rows": rows, "all": {k: float(v.mean()) for k, v in nme.items()}}
    table = "\n".join(lines)
    print(table)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    a.out.with_suffix(".md").write_text(f"# Error by head yaw (`python research/pose_curve.py --n {a.n}`)\n\n"
                                        "VALIDATION renders at the wide poses, the same tracked crops for every model; "
                                        "300-W NME over the 51 inner points, % of the outer-eye-corner "
                                        "distance, mean per bin.\n\n" + table + "\n")


if __name__ == "__main__":
    main()
