"""Ship a training checkpoint as the blendshape model's weights + model card (``blendbench ship blendshapes CKPT``).

A checkpoint of a fine-tune (``init`` = the shipped weights) keeps the shipped card's training record
as its earlier stage(s), so the card lists every stage and the total wall time.

:func:`ship` writes, into ``out_dir`` (default: models/blendshapes/weights/), ``blendshapes.pt`` (weights +
configs, no optimizer state), ``blendshapes.json`` (the measured metrics, read by the tests) and
``blendshapes.md`` (the model card). Every number is measured on held-out identities; the architecture is
the checkpoint's own config.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import torch

from models.atomic import atomic_write
from models.blendshapes.evaluate import (evaluate_model, identifiability, neutral_baseline, offline_fit_row,
                                         responsiveness, yaw_sweep)
from models.blendshapes.mixer import BlendshapeMixer, MixerConfig, flops_per_sample
from models.blendshapes.task import WEIGHTS_DIR
from models.blendshapes.train import SHIPPED_FIELDS
from models.training import count_params, export_weights, module_from_checkpoint

EVAL_N, EVAL_SEED = 2000, 0
N_FIT, N_RESPONSIVENESS, N_YAW = 500, 64, 256        # each capped at ``n``


def ship(ckpt: str | Path, out_dir: str | Path = WEIGHTS_DIR, n: int = EVAL_N, seed: int = EVAL_SEED,
         threads: int = 2, log=print) -> dict:
    """Write ``out_dir``/blendshapes.{pt,json,md} from the training checkpoint ``ckpt``; returns the card.
    ``n`` held-out samples for the MNE rows (and at most ``n`` for each probe)."""
    torch.set_num_threads(threads)
    out_dir = Path(out_dir)
    dst, card_json = out_dir / "blendshapes.pt", out_dir / "blendshapes.json"
    old = json.loads(card_json.read_text()) if card_json.exists() else {}
    model = module_from_checkpoint(ckpt, lambda c: BlendshapeMixer(MixerConfig(**c)))    # before writing anything
    meta = export_weights(ckpt, dst, keep=SHIPPED_FIELDS)
    this = {"steps": meta["step"], "wall_minutes": round((meta.get("wall_seconds") or 0) / 60, 1),
            "config": meta["config"]}
    earlier = old.get("train", {}).get("stages") or ([old["train"]] if "train" in old else [])
    stages = earlier + [this] if meta["config"].get("init") else [this]
    cfg = MixerConfig(**meta["config"]["model"])
    t0 = time.time()
    ev = evaluate_model(model, n, seed)
    resp = responsiveness(model, n=min(N_RESPONSIVENESS, n))
    yaw = yaw_sweep(model, n=min(N_YAW, n))
    base = neutral_baseline(n, seed)
    ident = identifiability()
    fit_noisy = offline_fit_row(min(N_FIT, n), seed, noisy=True)
    card = {
        "model": "blendshapes", "weights": dst.name, "sha256": hashlib.sha256(dst.read_bytes()).hexdigest(),
        "params": count_params(BlendshapeMixer(cfg)), "flops_per_sample": flops_per_sample(cfg),
        "train": {"steps": sum(st["steps"] for st in stages),
                  "wall_minutes": round(sum(st["wall_minutes"] for st in stages), 1),
                  "config": meta["config"], "stages": stages},
        "eval": {"n": n, "seed": seed, "seconds": round(time.time() - t0, 1)},
        "metrics": {"mne_clean": ev["mne_clean"], "mne_noisy": ev["mne_noisy"], "neutral_baseline": base,
                    "noisy_input_mne": ev["noisy_input_mne"], "rotation_deg_clean": ev["rotation_deg_clean"],
                    "rotation_deg_noisy": ev["rotation_deg_noisy"], "coef_mae_clean": ev["mae_clean"]["mean"],
                    "coef_mae_noisy": ev["mae_noisy"]["mean"]},
        "mae_per_blendshape_clean": ev["mae_clean"]["per_blendshape"],
        "responsiveness": resp, "yaw_sweep": yaw, "identifiability": ident,
        "offline_fit_noisy": {"mne": fit_noisy["mne"], "mae_mean": fit_noisy["mae_mean"]},
    }
    atomic_write(card_json, json.dumps(card, indent=1))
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
- Ship: `blendbench ship blendshapes <checkpoint>`.

## Metrics (held-out identities, n={n}, seed {seed}; `blendbench eval --full`)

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
  noisy held-out landmarks scores {f(fit_noisy['mne'])} (n = {min(N_FIT, n)}), i.e. {100 * fit_noisy['mne']['avg'] / base['avg']:.0f} % of the
  neutral baseline.
- Yaw sweep -45..45 deg: frontal {yaw['frontal']:.3f} %, worst {yaw['worst']:.3f} % (x{yaw['worst_ratio']:.2f}).
  Left blink under yaw, mean predicted (left, right):
  {', '.join(f"{k}: ({v['blinkL_pred_left']:.2f}, {v['blinkL_pred_right']:.2f})" for k, v in yaw['rows'].items())}.
"""
    atomic_write(out_dir / "blendshapes.md", md)
    log(f"shipped {dst} (+ {card_json.name}, blendshapes.md)")
    return card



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
