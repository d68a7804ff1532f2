"""Turn a training checkpoint into the shipped weights + model card.

    python scripts/ship_blendshapes.py runs/blendshapes.ckpt

writes models/weights/blendshapes.pt (weights + configs, no optimizer state),
models/weights/blendshapes.json (the measured metrics, read by the tests) and
models/weights/blendshapes.md (the model card).
"""
import json
import sys
import time
from pathlib import Path

import torch

from models.evaluate import evaluate_model, neutral_baseline, responsiveness, yaw_sweep
from models.mixer import BlendshapeMixer, MixerConfig, count_params, flops_per_sample
from models.registry import WEIGHTS_DIR, load_model
from models.train import export_weights

EVAL_N, EVAL_SEED = 2000, 0


def main(ckpt: Path) -> None:
    torch.set_num_threads(2)
    dst = WEIGHTS_DIR / "blendshapes.pt"
    meta = export_weights(ckpt, dst)
    model = load_model("blendshapes", dst)
    t0 = time.time()
    ev = evaluate_model(model, EVAL_N, EVAL_SEED)
    resp = responsiveness(model)
    yaw = yaw_sweep(model)
    base = neutral_baseline(EVAL_N, EVAL_SEED)
    cfg = MixerConfig(**meta["config"]["model"])
    card = {
        "model": "blendshapes", "weights": dst.name, "sha256": __import__("hashlib").sha256(dst.read_bytes()).hexdigest(),
        "params": count_params(BlendshapeMixer(cfg)), "flops_per_sample": flops_per_sample(cfg),
        "train": {"steps": meta["step"], "wall_minutes": round((meta.get("wall_seconds") or 0) / 60, 1),
                  "config": meta["config"]},
        "eval": {"n": EVAL_N, "seed": EVAL_SEED, "seconds": round(time.time() - t0, 1)},
        "metrics": {"mne_clean": ev["mne_clean"], "mne_noisy": ev["mne_noisy"], "neutral_baseline": base,
                    "noisy_input_mne": ev["noisy_input_mne"], "rotation_deg_clean": ev["rotation_deg_clean"],
                    "rotation_deg_noisy": ev["rotation_deg_noisy"], "coef_mae_clean": ev["mae_clean"]["mean"],
                    "coef_mae_noisy": ev["mae_noisy"]["mean"]},
        "mae_per_blendshape_clean": ev["mae_clean"]["per_blendshape"],
        "responsiveness": resp, "yaw_sweep": yaw,
    }
    (WEIGHTS_DIR / "blendshapes.json").write_text(json.dumps(card, indent=1))
    f = lambda d: f"{d['lips']:.2f} / {d['eyes']:.2f} / {d['avg']:.2f}"  # noqa: E731
    weak = {k: round(v, 2) for k, v in resp.items() if v < 0.5}
    tc = meta["config"]
    md = f"""# Model card: blendshapes (MLP-Mixer, 146 landmarks -> 52 blendshapes + 6D rotation)

- Weights: `{dst.name}` (sha256 `{card['sha256'][:16]}...`), {card['params']:,} parameters,
  {card['flops_per_sample'] / 1e6:.1f} MFLOP per face. Config: `{json.dumps(tc['model'])}`.
- Data: streamed from the synthetic data engine (ICT-FaceKit head, blendshape prior, yaw +-45 / pitch +-30 /
  roll +-30 deg), data seed {tc['seed']}; landmark jitter up to {tc['noise_max']} x the 2.4 %-MNE level
  ({100 * tc['p_clean']:.0f} % of samples clean).
- Training: {meta['step']} steps x batch {tc['batch']} ({meta['step'] * tc['batch'] / 1e6:.2f} M samples),
  AdamW lr {tc['lr']} -> {tc['lr_min']} cosine (time-budgeted: {tc['max_minutes']} min), loss
  {tc['w_coef']} x L2(coeffs) + {tc['w_lm']} x L2(rebuilt landmarks / IOD) + {tc['w_rot']} x L2(rotation);
  wall time {card['train']['wall_minutes']} min on 2 CPU cores (shared with other work).
- Command: `blendbench train --set max_minutes=88 --set steps=20000` (this run: started with 75, stopped at step 700 and resumed with 88) then
  `python scripts/ship_blendshapes.py runs/blendshapes.ckpt`.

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
- Yaw sweep -45..45 deg: frontal {yaw['frontal']:.3f} %, worst {yaw['worst']:.3f} % (x{yaw['worst_ratio']:.2f}).
  Left blink under yaw, mean predicted (left, right):
  {', '.join(f"{k}: ({v['blinkL_pred_left']:.2f}, {v['blinkL_pred_right']:.2f})" for k, v in yaw['rows'].items())}.
"""
    (WEIGHTS_DIR / "blendshapes.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/blendshapes.ckpt"))
