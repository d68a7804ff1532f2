"""How the blendshape model's accuracy depends on its input's landmark error.

For input jitter of 0 ... 1.5 x the noisy row's strength (2.4 % input MNE at 1 x), on the held-out
identities: the real-time model's MNE (coefficients rebuilt on the true identity and pose, as in
Table 1) and the oracle fit's (true identity AND pose given, best sparsity prior of a sweep; see
``models.blendshapes.evaluate.oracle_fit``) and, closer to what the model is given, the oracle fit with the true
pose but the identity fitted under the data's own prior, beside the all-neutral baseline and the issue's 25 %-of-neutral bar.
It answers two questions: how good must a landmark model be for the blendshape model to reach a
given accuracy, and at which input error an optimizer that knows the identity and pose stops
meeting the bar.

    python research/noise_curve.py [--n 300] [--seed 0] [--weights models/blendshapes/weights/blendshapes.pt]

writes reports/noise_curve.json and reports/noise_curve.png.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from models.blendshapes.task import NOISE_SIGMA_IOD, rebuild
from models.blendshapes.evaluate import neutral_baseline, noise_level_set, oracle_fit
from models.blendshapes.task import predict
from models.face.mne import mne
from models.registry import load_model

LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
LAMS = (0.0, 3.0, 10.0, 30.0)
BAR = 0.25


def curve(model, n: int, seed: int, log=print) -> dict:
    rows = []
    for level in LEVELS:
        es = noise_level_set(n, seed, level)
        truth = es.extra["batch"].landmarks146
        with torch.no_grad():
            m_in = mne(torch.as_tensor(es.inputs["landmarks"]), truth)
            m_model = mne(rebuild(predict(model, es.inputs["landmarks"])[0], es), truth)
        row = {"level": level, "input": m_in, "model": m_model}
        for key, known in (("oracle", True), ("oracle_pose", False)):
            with torch.no_grad():
                fits = {lam: mne(rebuild(oracle_fit(es, lam, level * NOISE_SIGMA_IOD, known), es), truth)
                        for lam in LAMS}
            lam = min(fits, key=lambda k: fits[k]["avg"])
            row[key], row[key + "_lam"] = fits[lam], lam
        rows.append(row)
        log(f"jitter x{level:.2f} (input MNE {m_in['avg']:.2f} %): model {m_model['avg']:.3f} %, oracle (identity "
            f"+ pose) {row['oracle']['avg']:.3f} %, oracle (pose only) {row['oracle_pose']['avg']:.3f} %", flush=True)
    neutral = neutral_baseline(n, seed)
    return {"n": n, "seed": seed, "neutral": neutral, "bar_share": BAR, "rows": rows,
            "meets_bar_up_to": {k: crossing(rows, k, BAR * neutral["avg"]) for k in ("model", "oracle", "oracle_pose")}}


def crossing(rows: list[dict], key: str, bar: float) -> float | None:
    """Input MNE (%) at which ``key``'s avg MNE rises through ``bar`` (linear between levels);
    None if it never meets the bar, the last level's input MNE if it never leaves it."""
    if rows[0][key]["avg"] > bar:
        return None
    for a, b in zip(rows, rows[1:]):
        ya, yb = a[key]["avg"], b[key]["avg"]
        if yb > bar:
            xa, xb = a["input"]["avg"], b["input"]["avg"]
            return xa + (bar - ya) / (yb - ya) * (xb - xa)
    return rows[-1]["input"]["avg"]


def plot(res: dict, path: Path) -> None:
    fig = Figure(figsize=(7, 4.5), dpi=110)
    ax = fig.add_subplot()
    x = [r["input"]["avg"] for r in res["rows"]]
    ax.plot(x, [r["model"]["avg"] for r in res["rows"]], "o-", label="real-time model (ours)")
    ax.plot(x, [r["oracle"]["avg"] for r in res["rows"]], "s--",
            label="oracle fit, true identity and pose given")
    ax.plot(x, [r["oracle_pose"]["avg"] for r in res["rows"]], "^--",
            label="oracle fit, true pose given, identity fitted (N(0,1) prior)")
    neutral = res["neutral"]["avg"]
    ax.axhline(neutral, color="grey", lw=1, label=f"all-neutral baseline {neutral:.2f} %")
    ax.axhline(BAR * neutral, color="red", lw=1, ls=":", label=f"bar: 25 % of neutral = {BAR * neutral:.2f} %")
    ax.axvline(2.4, color="black", lw=0.8, ls="-.", label="Table 1 noisy row (input 2.4 %)")
    ax.set_xlabel("input landmark MNE, % of IOD")
    ax.set_ylabel("MNE of rebuilt landmarks, avg %")
    ax.set_title(f"Blendshape accuracy vs input landmark error (held-out, n={res['n']}, seed {res['seed']})",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    FigureCanvasAgg(fig).print_png(str(path))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", default=None, help="blendshape weights or checkpoint (default: shipped)")
    ap.add_argument("--out", default="reports", help="folder for noise_curve.json / .png")
    a = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.time()
    res = curve(load_model("blendshapes", a.weights), a.n, a.seed)
    res["weights"] = a.weights or "models/blendshapes/weights/blendshapes.pt"
    res["seconds"] = round(time.time() - t0, 1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "noise_curve.json").write_text(json.dumps(res, indent=1))
    plot(res, out / "noise_curve.png")
    up = {k: "never" if v is None else f"{v:.2f} %" for k, v in res["meets_bar_up_to"].items()}
    print(f"meets the 25 % bar up to input MNE: model {up['model']}, oracle (identity + pose) {up['oracle']}, "
          f"oracle (pose only) {up['oracle_pose']}; wrote {out}/noise_curve.json, .png")


if __name__ == "__main__":
    main()
