"""Ship a landmark-training checkpoint as the landmark model's weights + model card
(``blendbench ship landmarks CKPT``).

:func:`ship` writes, into ``out_dir`` (default: models/landmarks/weights/), ``landmarks.pt`` (weights + config +
training evals, no optimizer state), ``landmarks.json`` (the measured metrics) and ``landmarks.md`` (the card).
Every number in the card is measured here, on held-out renders (eval seeds clear of the training shards); the
architecture is the checkpoint's own config.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import torch

from models.atomic import atomic_write
from models.blendshapes.evaluate import end_to_end
from models.landmarks.network import LandmarkConfig, LandmarkNet, flops
from models.landmarks.mirror import mirror_average
from models.landmarks.task import WEIGHTS_DIR, make_eval_set, predict, score_passes
from models.stages import lines as stage_lines
from models.landmarks.tracking import TRACK_RADIUS
from models.landmarks.train import SHIPPED_FIELDS
from models.training import count_params, export_weights, module_from_checkpoint, torch_latency_ms

N_EVAL, N_E2E, SEED = 200, 100, 0
FIRST_STEPS, FIRST_MINUTES = 22_389, 355      # the original training (STAGES)


def prior_text(prior: dict | None) -> str:
    """The card's note on how much training the weights a fine-tune started from had."""
    chain = _chain(prior)
    more = "".join(f", then a {p['step']:,}-step fine-tune ({(p.get('wall_seconds') or 0) / 60:.1f} min)"
                   + (f" blended {p['interpolation']['alpha']:g} with the weights before it" if p.get("interpolation") else "")
                   for p in chain)
    return f" (a fine-tune: the weights it started from had {FIRST_STEPS:,} steps, {FIRST_MINUTES} min, the first 7 stages{more})"

# How the shipped weights were trained (steps, command, note), for checkpoints from before the trainer recorded its
# stages (models/stages.py; newer checkpoints carry them and the card lists those). Each stage resumed the same
# checkpoint (runs/landmarks.ckpt) with a longer wall-time budget, so the cosine restarts from where that budget's
# fraction puts it (a warm restart).
BASE = "blendbench train --model landmarks --set steps=100000"
STAGES = [
    ("0 -> 1,200", f"{BASE} --set shards=23 --set max_minutes=31 --set eval_every=200", ""),
    ("1,200 -> 7,560", f"{BASE} --set shards=40 --set max_minutes=146 --set threads=1", ""),
    ("7,560 -> 8,600", f"{BASE} --set shards=40 --set max_minutes=261 --set threads=2 --set lr=1.5e-3",
     " (stopped by hand at a checkpoint to shorten the budget to the next line's)"),
    ("8,600 -> 14,055", f"{BASE} --set shards=40 --set max_minutes=244 --set threads=2 --set lr=1.5e-3", ""),
    ("14,055 -> 14,300", f"{BASE} --set shards=40 --set max_minutes=344 --set threads=2 --set lr=3e-3",
     " (stopped to switch on the tracked crops)"),
    ("14,300 -> 15,900", f"{BASE} --set shards=40 --set max_minutes=365 --set threads=2 --set lr=3e-3 --set p_tracked=0.7",
     " (70 % of the samples on tracked crops; the held-out curve is on tracked crops from here; stopped to shorten"
     " the budget to the next line's)"),
    ("15,900 -> end", f"{BASE} --set shards=40 --set max_minutes=355 --set threads=2 --set lr=3e-3 --set p_tracked=0.7",
     ""),
]


def interpolation_text(interp: dict | None) -> str:
    """The card's line for weights blended between the shipped ones and a fine-tune (research/landmark_interpolate.py)."""
    if not interp:
        return ""
    a = interp["alpha"]
    base = f"`{interp['base']}`" + (f" (sha256 {interp['base_sha256'][:12]}…)" if interp.get("base_sha256") else "")
    return (f"\nShipped weights = {1 - a:g} x {base} + {a:g} x the fine-tune above (`{interp['tuned']}`, "
            f"step {interp.get('tuned_step')}), every parameter and BatchNorm statistic (`python "
            f"research/landmark_interpolate.py --save {a:g} …`); alpha chosen on held-out data, never the test split "
            f"({interp.get('rule', 'see the README')}).\n" + graft_text(interp.get("graft")))


def graft_text(graft: dict | None) -> str:
    """The card's line for a factor run's difference from its control added to the weights (factor_ablation graft)."""
    if not graft:
        return ""
    return (f"\nThen + {graft['lambda']:g} x (`{graft['run']}` - `{graft['control']}`): what the `{graft['member']}` "
            f"factor's ablation run learned beyond its control run (same recipe without the factor), every parameter "
            f"and BatchNorm statistic (`python research/factor_ablation.py graft --member {graft['member']} "
            f"--lam {graft['lambda']:g} …`).\n")


def init_provenance(init: str | Path | None, shipped_from: dict | None = None) -> dict | None:
    """What the weights a fine-tune started from (``init``) say of their own making: steps, wall time, stages,
    blend and their own ``prior`` (a chain). Read before shipping, which may replace that very file; when
    ``init`` already holds a ship of this checkpoint (``shipped_from`` matches), its recorded ``prior`` is it."""
    if not init or not Path(init).is_file():
        return None
    try:
        w = torch.load(init, map_location="cpu", weights_only=False)
    except Exception:                          # an unreadable init: the card says less, shipping goes on
        return None
    if isinstance(w, dict) and shipped_from and w.get("shipped_from") == shipped_from:
        return w.get("prior")                 # shipping the same checkpoint again
    if not isinstance(w, dict) or not w.get("stages"):
        return None                           # the original weights: their stages are STAGES above
    return json.loads(json.dumps({"sha256": hashlib.sha256(Path(init).read_bytes()).hexdigest(), "step": w.get("step"),
                                  "wall_seconds": w.get("wall_seconds"), "stages": w.get("stages"),
                                  "interpolation": w.get("interpolation"), "prior": w.get("prior"),
                                  "init": (w.get("config") or {}).get("init")}))


def history_lines(prior: dict | None) -> list[str]:
    """The card's stage lines of the fine-tunes (and blends) before this one, oldest first."""
    out = []
    for p in _chain(prior):
        blend = interpolation_text(p.get("interpolation")).strip()
        out += ([f"- then from those weights (`init={p.get('init')}`, steps counted anew):"]
                + ["  " + line for line in stage_lines(p["stages"])]
                + ([f"  - {blend}"] if blend else [])
                + [f"  - (the result, sha256 {p['sha256'][:12]}…, is what the next fine-tune started from)"])
    return out


def _chain(prior: dict | None) -> list[dict]:
    return [] if not prior else _chain(prior.get("prior")) + [prior]


def ship(ckpt: str | Path, out_dir: str | Path = WEIGHTS_DIR, n: int = N_EVAL, seed: int = SEED,
         threads: int = 2, log=print) -> dict:
    """Write ``out_dir``/landmarks.{pt,json,md} from the training checkpoint ``ckpt``; returns the card.
    ``n`` held-out renders per set (at most ``n`` for the end-to-end rows)."""
    torch.set_num_threads(threads)
    out_dir = Path(out_dir)
    dst = out_dir / "landmarks.pt"
    model = module_from_checkpoint(ckpt, lambda c: LandmarkNet(LandmarkConfig.from_dict(c)))    # before writing anything
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    origin = {"checkpoint": str(Path(ckpt).resolve()), "step": ck.get("step")}
    prior = init_provenance((ck.get("config") or {}).get("init"), origin)
    del ck
    meta = export_weights(ckpt, dst, keep=SHIPPED_FIELDS, extra={"prior": prior, "shipped_from": origin})
    cfg = meta["config"]
    net = LandmarkNet(LandmarkConfig.from_dict(cfg["model"]))
    n_e2e = min(N_E2E, n)
    t0 = time.time()
    sets = {}
    run = lambda x: predict(model, x)  # noqa: E731
    for noisy in (False, True):
        key = "noisy" if noisy else "clean"
        r = score_passes(run, n, seed, noisy)
        sets[key] = r["tracked"]
        sets[f"box_{key}_one_pass"], sets[f"box_{key}_two_passes"] = r["box_one_pass"], r["box_two_passes"]
    r = score_passes(lambda x: mirror_average(run, x), n, seed, False)      # what `blendbench run` does on a picture
    sets["mirror_clean"], sets["box_clean_two_passes_mirror"] = r["tracked"], r["box_two_passes"]
    e2e = end_to_end(n_e2e, seed, landmark_model=model)
    e2e_art = end_to_end(n_e2e, seed, artefacts=True, landmark_model=model)
    x = torch.from_numpy(make_eval_set(1, seed, False).inputs["image"])
    latency = torch_latency_ms(model, x)
    card = {
        "model": "landmarks", "weights": dst.name,
        "sha256": hashlib.sha256(dst.read_bytes()).hexdigest(),
        "params": count_params(net), "flops": flops(net),
        "train": {"steps": meta["step"], "wall_minutes": round((meta.get("wall_seconds") or 0) / 60, 1),
                  "config": cfg, "evals": meta.get("evals", []), "interpolation": meta.get("interpolation")},
        "eval": {"n": n, "n_end_to_end": n_e2e, "seed": seed, "seconds": round(time.time() - t0, 1)},
        "metrics": {"mne_clean": sets["clean"], "mne_noisy": sets["noisy"], "mne_mirror_clean": sets["mirror_clean"],
                    **{f"mne_{k}": v for k, v in sets.items() if k.startswith("box_")},
                    "end_to_end": e2e["realtime_from_landmarks"], "end_to_end_artefacts": e2e_art["realtime_from_landmarks"],
                    "landmarks_e2e_set": e2e["landmark_model"], "realtime_true_landmarks": e2e["realtime_true_landmarks"]},
        "torch_ms_1_thread": latency,
    }
    atomic_write(out_dir / "landmarks.json", json.dumps(card, indent=1))
    f = lambda d: f"{d['lips']:.2f} | {d['eyes']:.2f} | {d['avg']:.2f}"  # noqa: E731
    recorded = meta.get("stages") or []
    old = [f"- {steps}: `{cmd}`{note}" for steps, cmd, note in STAGES]
    if recorded and cfg.get("init"):      # a fine-tune of the shipped weights: their history, then this run's
        stages = "\n".join(old + history_lines(prior)
                           + [f"- then from those weights (`init={cfg['init']}`, steps counted anew):"]
                           + ["  " + line for line in stage_lines(recorded)])
        n_stages = len(STAGES) + len(recorded) + sum(len(p["stages"]) for p in _chain(prior))
    else:
        stages = "\n".join(stage_lines(recorded) if recorded else old)
        n_stages = len(recorded or STAGES)
    curve = ", ".join(f"{e['step']} {e['avg']:.2f}" for e in card["train"]["evals"])
    md = f"""# landmarks: MobileNetV2 face landmark model (shipped weights)

`models/landmarks/weights/landmarks.pt`: registry name `landmarks` (`models/landmarks/task.py`); architecture
`models/landmarks/network.py`, config `{json.dumps(cfg['model'])}`.

| | |
|---|---|
| input | `image` [1, 256, 256, 3] float32 in [0, 1], NHWC RGB face crop |
| output | `landmarks` [1, 478, 3]: x, y in crop pixels, z relative depth |
| params / FLOPs | {card['params']:,} / {card['flops'] / 1e6:.0f} MFLOPs per image |
| data | {cfg['shards']} cached shards x {cfg['shard_size']} renders (`{cfg['data_dir']}`, shard k drawn with seed (data seed, k)), data seed {cfg['seed']}, look `{cfg.get('look', 'plain')}` (realism factors `{cfg.get('factors', 'all') if cfg.get('look') == 'real' else 'none'}`, `models/landmarks/appearance.py`), wide poses on odd shards: {cfg.get('wide_poses', False)}, teeth-baring smiles in {100 * cfg.get('p_teeth', 0.0):.0f} % of the shard faces; camera artefacts on the fly; each sample on a box crop (crop jitter) or, with probability `p_tracked` = {cfg.get('p_tracked', 0.0)}, on a tracked crop (`models/landmarks/tracking.py`: eyes level, landmark RMS radius {TRACK_RADIUS:g} px, perturbed) |
| loss | mean 2D point distance / true IOD (146-subset points counted twice) + {cfg['w_z']} x L1 depth / IOD (why: `models/landmarks/train.py`) |
| optimizer | AdamW lr {cfg['lr']} -> {cfg['lr_min']}, warm-up {cfg['warmup']}, wall-time cosine (budget {cfg['max_minutes']} min), batch {cfg['batch']}, weight decay {cfg['weight_decay']} |
| steps / wall time | {meta['step']:,} steps, {card['train']['wall_minutes']} min on shared CPU cores{prior_text(prior) if cfg.get('init') else ''}, in {n_stages} stages (below) |
| command | the stages below, then `blendbench ship landmarks runs/landmarks.ckpt` |

Stages (steps: command):

{stages}
{interpolation_text(meta.get("interpolation"))}
## Measured (`blendbench ship landmarks`; held-out renders, seed {seed}; 146-subset MNE in %)

| set | lips | eyes | avg |
|---|---|---|---|
| **tracked crops** (the model's input in the pipeline), clean renders (n = {n}) | {f(sets['clean'])} |
| tracked crops, camera artefacts (n = {n}) | {f(sets['noisy'])} |
| box crops (the renders as framed), clean, one pass | {f(sets['box_clean_one_pass'])} |
| box crops, clean, two passes (box, then the tracked crop the first pass defines) | {f(sets['box_clean_two_passes'])} |
| box crops, camera artefacts + crop jitter, one pass | {f(sets['box_noisy_one_pass'])} |
| box crops, camera artefacts + crop jitter, two passes | {f(sets['box_noisy_two_passes'])} |
| tracked crops, clean, each pass mirror averaged (`models/landmarks/mirror.py`) | {f(sets['mirror_clean'])} |
| box crops, clean, two passes, each mirror averaged (`blendbench run` on a picture mirrors the second only: `research/picture_passes.py`) | {f(sets['box_clean_two_passes_mirror'])} |
| end-to-end: image -> landmarks -> `blendshapes` -> 146 rebuilt on the true identity/pose (clean, n = {n_e2e}) | {f(e2e['realtime_from_landmarks'])} |
| end-to-end with camera artefacts (no crop jitter, so the true pose holds; n = {n_e2e}) | {f(e2e_art['realtime_from_landmarks'])} |
| (the same `blendshapes` fed the true landmarks) | {f(e2e['realtime_true_landmarks'])} |

Tracked crop: the similarity that puts the eye line level, the landmarks' centroid at the crop centre and their RMS
radius at {TRACK_RADIUS:g} px, made from the first pass's landmarks (from the last frame's in a video); the held-out
tracked sets make it from the true landmarks perturbed as much as a first pass errs (centre 0.8 px, scale 1.6 %,
roll 1.8 deg, one s.d.). The end-to-end rows run both passes. Mirror averaged: each pass is the mean of the crop's
landmarks and its mirror image's, mapped back (twice the landmark time; the harness's rows and the video loop run
one pass per crop).

Training curve ({'VALIDATION split (its own seeds, apart from the test split above)' if cfg.get('init') else 'held-out'} MNE avg % on
{cfg['eval_n']} renders, by step{'' if cfg.get('init') else '; box crops up to step 14,300, tracked crops after'}): {curve}.

torch, 1 thread, this machine (shared): p50 {card['torch_ms_1_thread']['p50']:.1f} ms, p90 {card['torch_ms_1_thread']['p90']:.1f} ms
per image. Per-variant accuracy and latency (ONNX / TFLite, fp32 / fp16 / int8) are in the nightly report.
"""
    atomic_write(out_dir / "landmarks.md", md)
    log(f"shipped {dst} (+ landmarks.json, landmarks.md)")
    return card
