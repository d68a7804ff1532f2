"""Turn a training checkpoint into the shipped weights + model card.

    python models/blendshapes/ship.py runs/blendshapes.ckpt

A checkpoint of a fine-tune (``init`` = the shipped weights) keeps the shipped card's training record
as its earlier stage(s), so the card lists every stage and the total wall time.

writes models/blendshapes/weights/blendshapes.pt (weights + configs, no optimizer state),
models/blendshapes/weights/blendshapes.json (the measured metrics, read by the tests) and
models/blendshapes/weights/blendshapes.md (the model card).
"""
import json
import sys
import time
from pathlib import Path

import torch

from models.blendshapes.evaluate import (evaluate_model, identifiability, neutral_baseline, offline_fit_row,
                             responsiveness, yaw_sweep)
from models.blendshapes.mixer import BlendshapeMixer, MixerConfig, count_params, flops_per_sample
from models.blendshapes.task import WEIGHTS_DIR
from models.registry import load_model
from models.blendshapes.train import export_weights

EVAL_N, EVAL_SEED = 2000, 0


def main(ckpt: Path) -> None:
    torch.set_num_threads(2)
    dst = WEIGHTS_DIR / "blendshapes.pt"
    old = json.loads((WEIGHTS_DIR / "blendshapes.json").read_text()) if (WEIGHTS_DIR / "blendshapes.json").exists() else {}
    meta = export_weights(ckpt, dst)
    this = {"steps": meta["step"], "wall_minutes": round((meta.get("wall_seconds") or 0) / 60, 1),
            "config": meta["config"]}
    stages = (old.get("train", {}).get("stages") or [old["train"]]) + [this] if meta["config"].get("init") else [this]
    model = load_model("blendshapes", dst)
    t0 = time.time()
    ev = evaluate_model(model, EVAL_N, EVAL_SEED)
    resp = responsiveness(model)
    yaw = yaw_sweep(model)
    base = neutral_baseline(EVAL_N, EVAL_SEED)
    ident = identifiability()
    fit_noisy = offline_fit_row(500, EVAL_SEED, noisy=True)
    cfg = MixerConfig(**meta["config"]["model"])
    card = {
        "model": "blendshapes", "weights": dst.name, "sha256": __import__("hashlib").sha256(dst.read_bytes()).hexdigest(),
        "params": count_params(BlendshapeMixer(cfg)), "flops_per_sample": flops_per_sample(cfg),
        "train": {"steps": sum(st["steps"] for st in stages),
                  "wall_minutes": round(sum(st["wall_minutes"] for st in stages), 1),
                  "config": meta["config"], "stages": stages},
        "eval": {"n": EVAL_N, "seed": EVAL_SEED, "seconds": round(time.time() - t0, 1)},
        "metrics": {"mne_clean": ev["mne_clean"], "mne_noisy": ev["mne_noisy"], "neutral_baseline": base,
                    "noisy_input_mne": ev["noisy_input_mne"], "rotation_deg_clean": ev["rotation_deg_clean"],
                    "rotation_deg_noisy": ev["rotation_deg_noisy"], "coef_mae_clean": ev["mae_clean"]["mean"],
                    "coef_mae_noisy": ev["mae_noisy"]["mean"]},
        "mae_per_blendshape_clean": ev["mae_clean"]["per_blendshape"],
        "responsiveness": resp, "yaw_sweep": yaw, "identifiability": ident,
        "offline_fit_noisy": {"mne": fit_noisy["mne"], "mae_mean": fit_noisy["mae_mean"]},
    }
    (WEIGHTS_DIR / "blendshapes.json").write_text(json.dumps(card, indent=1))
    f = lambda d: f"{d['lips']:.2f} / {d['eyes']:.2f} / {d['avg']:.2f}"  # noqa: E731
    weak = {k: round(v, 2) for k, v in resp.items() if v < 0.5}
    tc = meta["config"]
    stage_lines = "\n".join(_stage_line(i, st) for i, st in enumerate(stages, 1))
    hard = sorted(ident, key=lambda k: ident[k]["distinct_pct"])[:12]
    md = f"""# Model card: blendshapes (MLP-Mixer, 146 landmarks -> 52 blendshapes + 6D rotation)

- Weights: `{dst.name}` (sha256 `{card['sha256'][:16]}...`), {card['params']:,} parameters,
  {card['flops_per_sample'] / 1e6:.1f} MFLOP per face. Config: `{json.dumps(tc['model'])}`.
- Data: streamed from the synthetic data engine (ICT-FaceKit head, blendshape prior, roll +-30 / pitch +-30 deg,
  yaw +-45 deg unless a stage says more); landmark jitter up to {tc['noise_max']} x the 2.4 %-MNE level
  ({100 * tc['p_clean']:.0f} % of samples clean).
- Training, {len(stages)} stage(s), {card['train']['steps']} steps in all, {card['train']['wall_minutes']} min wall time
  on 2 CPU cores shared with other work; loss {tc['w_coef']} x L2(coeffs) + {tc['w_lm']} x L2(rebuilt landmarks / IOD)
  + {tc['w_rot']} x L2(rotation), AdamW, batch {tc['batch']}, cosine lr (time-budgeted):
{stage_lines}
- Ship: `python models/blendshapes/ship.py <checkpoint>`.

## Metrics (held-out identities, n={EVAL_N}, seed {EVAL_SEED}; `blendbench eval --full`)

| | lips / eyes / avg MNE % |
|---|---|
| real-time, clean input | {f(ev['mne_clean'])} |
| real-time, noisy input (input MNE {ev['noisy_input_mne']['avg']:.2f} %) | {f(ev['mne_noisy'])} |
| all-neutral baseline | {f(base)} |

- Rotation error: clean mean {ev['rotation_deg_clean']['mean']:.2f} deg (p95 {ev['rotation_deg_clean']['p95']:.2f}),
  noisy mean {ev['rotation_deg_noisy']['mean']:.2f} deg.
- Coefficient MAE (51 shapes): clean {ev['mae_clean']['mean']:.4f}, noisy {ev['mae_noisy']['mean']:.4f}.
- Responsiveness (true 0 -> 1, others neutral): {51 - len(weak)}/51 outputs rise by >= 0.5; weak: {weak or 'none'}.
- Why some shapes are weak (`models.blendshapes.evaluate.identifiability`, mean identity, frontal): the share of a shape's
  2D landmark motion that no non-negative mix of the other shapes plus a small rigid motion explains, times
  the motion, in % of IOD. The 12 least distinct: {', '.join(f"{k} {ident[k]['distinct_pct']:.2f}" for k in hard)}
  (jawOpen, for scale: {ident['jawOpen']['distinct_pct']:.2f}; the noisy input is off by 2.4 % per landmark).
- What an optimizer recovers from the noisy input: the offline fitter (true identity, fitted pose) on the same
  noisy held-out landmarks scores {f(fit_noisy['mne'])} (n = 500), i.e. {100 * fit_noisy['mne']['avg'] / base['avg']:.0f} % of the
  neutral baseline.
- Yaw sweep -45..45 deg: frontal {yaw['frontal']:.3f} %, worst {yaw['worst']:.3f} % (x{yaw['worst_ratio']:.2f}).
  Left blink under yaw, mean predicted (left, right):
  {', '.join(f"{k}: ({v['blinkL_pred_left']:.2f}, {v['blinkL_pred_right']:.2f})" for k, v in yaw['rows'].items())}.
"""
    (WEIGHTS_DIR / "blendshapes.md").write_text(md)
    print(md)


def _stage_line(i: int, st: dict) -> str:
    c = st["config"]
    extra = []
    if c.get("init"):
        extra.append(f"fine-tune of the stage-{i - 1} weights")
    if c.get("p_isolated"):
        extra.append(f"{100 * c['p_isolated']:.0f} % isolated-shape samples")
    if c.get("yaw_deg", 45.0) != 45.0:
        extra.append(f"yaw +-{c['yaw_deg']:g} deg")
    sets = [f"steps={c['steps']}", f"max_minutes={c.get('max_minutes')}", f"lr={c['lr']}", f"seed={c['seed']}"]
    if c.get("p_isolated") is not None:
        sets.append(f"p_isolated={c['p_isolated']}")
    if c.get("yaw_deg", 45.0) != 45.0:
        sets.append(f"yaw_deg={c['yaw_deg']}")
    if c.get("init"):
        sets.append(f"init={c['init']}")
    return (f"  {i}. {st['steps']} steps, {st['wall_minutes']} min, lr {c['lr']} -> {c['lr_min']}, data seed {c['seed']}"
            f"{'; ' + ', '.join(extra) if extra else ''}: `blendbench train {' '.join('--set ' + x for x in sets)}`")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/blendshapes.ckpt"))
