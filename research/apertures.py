"""How well landmark weights open and close eyes and mouths, and what the blendshape model reads from them.

    python research/apertures.py [--weights A.pt --label a ...] [--n 256] [--out reports/apertures]

VALIDATION renders (plain look, tracked crops, clean; ``--n``), per landmark weights, one pass per crop: the
146-subset MNE; the opening error of the eyes' 10 and the inner lips' 7 lid / lip pairs
(``models.face.topology.APERTURE_PAIRS``: distance between the predicted and the true upper-minus-lower vector,
% IOD, ``models.landmarks.train.aperture_error``); on the faces with eyeBlink > 0.7 (both sides' mean) the true and
predicted mean lid gap (% IOD) and the blendshape model's (``--blendshapes``, default shipped) eyeBlink on the predicted points (on the true
points for reference); over all faces the blendshape model's mean absolute error and Pearson r against the true
51 coefficients. ``--mirror`` also scores each weights mirror averaged (``<label>+mirror``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

BLINK = 0.7


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", action="append", default=[], help="landmark weights (default: shipped)")
    ap.add_argument("--label", action="append", default=[])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--mirror", action="store_true")
    ap.add_argument("--blendshapes", help="blendshape weights that read the points (default: shipped)")
    ap.add_argument("--out", type=Path, default=Path("reports/apertures"))
    a = ap.parse_args()
    import torch

    from models.face.topology import APERTURE_PAIRS, LEFT_EYE_OUTER, RIGHT_EYE_OUTER, blendshape_names, subset146
    from models.landmarks.mirror import mirror_average
    from models.landmarks.task import VAL_SEED_OFFSET, predict, render_batch, render_set
    from models.landmarks.train import aperture_error
    from models.registry import load_model
    torch.set_num_threads(2)
    sub, names = subset146(), blendshape_names()
    keep = [i for i, nm in enumerate(names) if nm != "_neutral"]
    blinks = [keep.index(names.index(f"eyeBlink{s}")) for s in ("Left", "Right")]
    bs = load_model("blendshapes", a.blendshapes)

    def read(pts: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return np.clip(bs(torch.from_numpy(np.ascontiguousarray(pts, np.float32)))[0].numpy(), 0, 1)[:, keep]

    imgs, lms = render_set(a.n, VAL_SEED_OFFSET, augment=False, tracked=True)
    truth = render_batch(a.n, VAL_SEED_OFFSET).coeffs.numpy()[:, keep]
    closed = truth[:, blinks].mean(1) > BLINK
    iod = np.linalg.norm(lms[:, LEFT_EYE_OUTER, :2] - lms[:, RIGHT_EYE_OUTER, :2], axis=1)
    n_eye = len(APERTURE_PAIRS["eyes"])
    up = np.array([p[0] for p in APERTURE_PAIRS["eyes"]])
    lo = np.array([p[1] for p in APERTURE_PAIRS["eyes"]])

    def lid_gap(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x[:, up, :2] - x[:, lo, :2], axis=-1).mean(1) / iod * 100

    weights = a.weights or [None]
    labels = a.label or [Path(w).stem if w else "shipped" for w in weights]
    runs = {}
    for lab, w in zip(labels, weights):
        net = load_model("landmarks", w)
        runs[lab] = lambda x, net=net: predict(net, x)
        if a.mirror:
            runs[lab + "+mirror"] = lambda x, net=net: mirror_average(lambda b: predict(net, b), x)
    t_read = read(lms[:, sub, :2])
    rows = [{"weights": "(true points)", "blink_read": float(t_read[closed][:, blinks].mean()),
             "true_gap_closed": float(lid_gap(lms)[closed].mean()), "pred_gap_closed": float(lid_gap(lms)[closed].mean()),
             "coef_mae": float(np.abs(t_read - truth).mean()), "coef_r": float(np.corrcoef(t_read.ravel(), truth.ravel())[0, 1])}]
    for lab, run in runs.items():
        pred = run(imgs)
        err = 100 * aperture_error(torch.from_numpy(pred), torch.from_numpy(lms), torch.from_numpy(iod)).numpy()
        d = np.linalg.norm(pred[:, sub, :2] - lms[:, sub, :2], axis=-1).mean(1) / iod * 100
        r = read(pred[:, sub, :2])
        rows.append({"weights": lab, "mne146": float(d.mean()), "eye_opening_err": float(err[:, :n_eye].mean()),
                     "lip_opening_err": float(err[:, n_eye:].mean()),
                     "eye_opening_err_closed": float(err[closed, :n_eye].mean()),
                     "true_gap_closed": float(lid_gap(lms)[closed].mean()), "pred_gap_closed": float(lid_gap(pred)[closed].mean()),
                     "blink_read": float(r[closed][:, blinks].mean()), "coef_mae": float(np.abs(r - truth).mean()),
                     "coef_r": float(np.corrcoef(r.ravel(), truth.ravel())[0, 1])})
        print(rows[-1], flush=True)
    lines = [f"# Eye and mouth openings (`python research/apertures.py`; VALIDATION, n = {a.n}, {int(closed.sum())} faces "
             f"with eyeBlink > {BLINK})", "",
             "| landmarks | MNE146 % | eye opening err % IOD (closed eyes) | inner-lip opening err | lid gap on closed eyes: "
             "pred / true | eyeBlink read there | coefficients MAE / r |", "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "mne146" not in r:
            lines.append(f"| {r['weights']} | | | | {r['true_gap_closed']:.2f} / {r['true_gap_closed']:.2f} | "
                         f"{r['blink_read']:.2f} | {r['coef_mae']:.4f} / {r['coef_r']:.3f} |")
            continue
        lines.append(f"| {r['weights']} | {r['mne146']:.2f} | {r['eye_opening_err']:.2f} ({r['eye_opening_err_closed']:.2f}) | "
                     f"{r['lip_opening_err']:.2f} | {r['pred_gap_closed']:.2f} / {r['true_gap_closed']:.2f} | "
                     f"{r['blink_read']:.2f} | {r['coef_mae']:.4f} / {r['coef_r']:.3f} |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps({"n": a.n, "split": "val", "closed": int(closed.sum()),
                                                      "rows": rows}, indent=1))
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
