"""Turn a detector-training checkpoint into the shipped weights + model card.

    blendbench ship detector runs/detector.ckpt

writes models/detector/weights/detector.pt (weights + config + training evals, no optimizer state),
detector.json (the measured metrics) and detector.md (the card). Every number is measured here, on the
test split of composed held-out images (``models.detector.task.make_eval_set``: heads rendered for the
set, seeds apart from the training shards and from the validation pool the training curve used).
"""
import json
import time
from pathlib import Path

import torch

from models.atomic import atomic_write
from models.detector.network import DetectorConfig, FaceDetector, flops
from models.detector.task import SMALL_PX, WEIGHTS_DIR, make_eval_set, operating_threshold, predict, score
from models.stages import lines as stage_lines
from models.training import count_params, export_weights, module_from_checkpoint, torch_latency_ms

N_EVAL, SEED = 300, 0
N_PHOTOS = 24          # composed group photos per split (models.detector.photos)


def picture_metrics(model, n: int = N_PHOTOS) -> dict:
    """Recall / precision of ``detect_faces`` with ``model`` on the composed group photos: threshold chosen on the
    validation photos, then the test photos scored with it."""
    from models.detector.detect import FINE, detect_faces, model_run
    from models.detector.photos import GRID, photos, picture_threshold, scores_at
    run = model_run(model)
    got = {}
    for split in ("val", "test"):
        shots = photos(split, n)
        got[split] = (shots, [detect_faces(pic, 12, run, threshold=min(GRID), levels=FINE) for pic, _ in shots])
    thr = picture_threshold(got["val"][1], got["val"][0])
    return {"n": n, "threshold": thr, **{k: scores_at(d, shots, thr) for k, (shots, d) in got.items()}}


def ship(ckpt: str | Path, out_dir: str | Path = WEIGHTS_DIR, n: int = N_EVAL, seed: int = SEED,
         threads: int = 2, log=print) -> dict:
    """Write ``out_dir``/detector.{pt,json,md} from the training checkpoint ``ckpt``; returns the card."""
    torch.set_num_threads(threads)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dst = out_dir / "detector.pt"
    model = module_from_checkpoint(ckpt, lambda c: FaceDetector(DetectorConfig.from_dict(c))).eval()
    meta = export_weights(ckpt, dst, keep=("wall_seconds", "evals", "stages"))
    N_EVAL, SEED = n, seed                                                   # noqa: N806 (the card's names)
    t0 = time.time()
    val = make_eval_set(N_EVAL, SEED, True, split="val")
    threshold = operating_threshold(predict(model, val.inputs["image"]), val)   # chosen on validation only
    sets = {}
    for noisy in (False, True):
        es = make_eval_set(N_EVAL, SEED, noisy)
        sets["b" if noisy else "a"] = score(predict(model, es.inputs["image"]), es, threshold)
    pictures = picture_metrics(model)
    x = torch.from_numpy(make_eval_set(1, SEED, False).inputs["image"])
    latency = torch_latency_ms(model, x)
    cfg = meta["config"]
    net = FaceDetector(DetectorConfig.from_dict(cfg["model"]))
    card = {"model": "detector", "weights": dst.name,
            "sha256": __import__("hashlib").sha256(dst.read_bytes()).hexdigest(),
            "params": count_params(net), "flops": flops(net),
            "train": {"steps": meta["step"], "wall_minutes": round((meta.get("wall_seconds") or 0) / 60, 1),
                      "config": cfg, "evals": meta.get("evals", [])},
            "eval": {"n_images": N_EVAL, "seed": SEED, "seconds": round(time.time() - t0, 1)},
            "threshold": threshold, "metrics": {"test_a": sets["a"], "test_b": sets["b"]},
            "picture_threshold": pictures["threshold"], "pictures": pictures,
            "torch_ms_1_thread": latency}
    atomic_write(out_dir / "detector.json", json.dumps(card, indent=1))
    bar = all(s["recall"] >= 0.95 and s["precision"] >= 0.95 for s in sets.values())
    pt = pictures["test"]
    bar_pictures = pt["recall"] >= 0.95 and pt["precision"] >= 0.95
    f = lambda s: (f"{s['ap']:.3f} | {s['recall']:.3f} | {s['precision']:.3f} | {s['recall_at_p95']:.3f} | "  # noqa: E731
                   f"{s['recall_large']:.3f} | {s['n_faces']} ({s['n_small']} < {SMALL_PX} px)")
    curve = ", ".join(f"{e['step']} {e['ap']:.3f}" for e in card["train"]["evals"])
    md = f"""# detector: BlazeFace-like face detector (shipped weights)

`models/detector/weights/detector.pt`: registry name `detector` (`models/detector/task.py`); architecture
`models/detector/network.py`, config `{json.dumps(cfg['model'])}`.

| | |
|---|---|
| input | `image` [1, 128, 128, 3] float32 in [0, 1], NHWC RGB: the whole picture letterboxed (and, for pictures over 320 px, overlapping tiles: `models/detector/detect.py`) |
| outputs | `regressors` [1, 896, 4] box offsets of the 896 anchors (16x16 x 2 + 8x8 x 6; decoding `models/detector/anchors.py`), `classificators` [1, 896, 1] logits |
| box | the extent of the face's 478 landmarks (forehead to chin, cheek to cheek); `blendbench run` crops it with margin 1.8, the framing of the landmark model's box crops |
| params / FLOPs | {card['params']:,} / {card['flops'] / 1e6:.0f} MFLOPs per view |
| data | heads of the landmark renders with the realism look (`{cfg['data_dir']}`, {cfg['shards']} shards at most, taken in as they were rendered), 0-6 per image, box side 7-110 px, on package pictures / gradients / noise / clutter, camera artefacts (`models/detector/data.py`) |
| loss | focal loss (alpha 0.25, gamma 2) + smooth-L1 box offsets, per positive anchor (IoU >= 0.45, best anchor always) |
| optimizer | AdamW lr {cfg['lr']} -> {cfg['lr_min']}, warm-up {cfg['warmup']}, wall-time cosine (budget {cfg['max_minutes']} min), batch {cfg['batch']} |
| steps / wall time | {meta['step']:,} steps, {card['train']['wall_minutes']} min on shared CPU cores (1 thread) |

Stages (steps: command):

{chr(10).join(stage_lines(meta.get('stages') or []))}

## Measured (`blendbench ship detector runs/detector.ckpt`; test split, {N_EVAL} composed images per set, seed {SEED})

Threshold {threshold:g}: the lowest score at which precision stays >= 0.95 on the VALIDATION pool ({N_EVAL}
composed images of its own heads), stored in `detector.json` and used by `detect_faces` by default; a detection
counts when its IoU with a true box is >= 0.5.

| set | AP@0.5 | recall | precision | best recall at precision >= 0.95 | recall, faces >= {SMALL_PX} px | true faces |
|---|---|---|---|---|---|---|
| test composition A | {f(sets['a'])} |
| test composition B | {f(sets['b'])} |

**Pictures** (`detect_faces`: the whole picture, 3x3 half and 7x7 quarter tiles, mirrored views, one NMS; composed
group photos of `models/detector/photos.py`, {pictures['n']} per split, 4-6 held-out heads each at IOD 30-80 px):
threshold {pictures['threshold']:g} chosen on the validation photos (the lowest with precision >= 0.95), stored
as `picture_threshold` and used by `detect_faces` by default.

| photos | faces | recall | precision | detected / extra / missed |
|---|---|---|---|---|
{chr(10).join(f"| {k} | {v['tp'] + v['missed']} | {v['recall']:.3f} | {v['precision']:.3f} | {v['tp']} / {v['fp']} / {v['missed']} |" for k, v in (("validation", pictures['val']), ("test", pt)))}

The release bar (recall >= 95 % at precision >= 95 % on held-out renders): per 128x128 view (faces of 7-110 px
box side, a third of them under {SMALL_PX} px) **{'met' if bar else 'not met'}**; on the test group photos
**{'met' if bar_pictures else 'not met'}**.

Training curve (validation pool, its own seeds; AP by step): {curve}.

torch, 1 thread, this machine (shared): p50 {card['torch_ms_1_thread']['p50']:.1f} ms, p90
{card['torch_ms_1_thread']['p90']:.1f} ms per 128x128 view.
"""
    atomic_write(out_dir / "detector.md", md)
    log(md)
    return card
