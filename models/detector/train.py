"""Train the face detector on composed images (one readable loop, as models/landmarks/train.py).

Faces: the landmark-render shards (``data_dir``, rendered with the realism look; ``live_shards`` takes in
shards another process is still rendering). Every step composes a fresh batch (``models.detector.data``).
Loss: focal loss (alpha 0.25, gamma 2) over the non-ignored anchors plus smooth-L1 on the matched
anchors' box offsets, both per positive anchor. The curve is scored every ``eval_every`` steps on the
validation pool (its own seeds; the card's test pool is another). AdamW, warm-up + wall-time cosine;
checkpoints hold model, optimizer, step, sampler state and the config, so ``train`` resumes.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from models import stages
from models.detector.data import ShardFaces, training_batch
from models.detector.network import DetectorConfig, FaceDetector
from models.errors import BadInput
from models.training import TrainProgress, apply_overrides, count_params, lr_at, resume_checkpoint, save_checkpoint


@dataclass
class DetectorTrainConfig:
    model: DetectorConfig = field(default_factory=DetectorConfig)
    steps: int = 20000
    batch: int = 32
    lr: float = 3e-3
    lr_min: float = 3e-5
    warmup: int = 200
    weight_decay: float = 1e-4
    w_box: float = 1.0
    seed: int = 0
    threads: int = 1
    data_dir: str = "runs/landmark_shards_real"
    shards: int = 24
    live_shards: bool = True
    eval_every: int = 500
    eval_n: int = 128
    ckpt_every: int = 100
    max_minutes: float = 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_overrides(cls, overrides: dict) -> "DetectorTrainConfig":
        return apply_overrides(cls(), overrides)


def detector_loss(reg: torch.Tensor, cls: torch.Tensor, labels: torch.Tensor, targets: torch.Tensor,
                  w_box: float) -> dict[str, torch.Tensor]:
    logit = cls[..., 0]
    valid = labels >= 0
    pos = labels == 1
    y = pos.float()
    p = torch.sigmoid(logit)
    ce = F.binary_cross_entropy_with_logits(logit, y, reduction="none")
    pt = p * y + (1 - p) * (1 - y)
    focal = (0.25 * y + 0.75 * (1 - y)) * (1 - pt) ** 2 * ce
    npos = pos.sum().clamp_min(1).float()
    l_cls = (focal * valid).sum() / npos
    l_box = F.smooth_l1_loss(reg[pos], targets[pos], reduction="sum") / npos if pos.any() else reg.sum() * 0
    return {"loss": l_cls + w_box * l_box, "cls": l_cls, "box": l_box}



def train(cfg: DetectorTrainConfig, out: Path, resume: bool = True, progress: bool = True, log=print) -> dict:
    from models.detector.task import make_eval_set, predict, score
    from models.landmarks.appearance import LookConfig
    from models.landmarks.train import LandmarkTrainConfig, ShardCache, existing_shards
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model = FaceDetector(cfg.model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, 1 << 21])
    step, wall, evals, history_stages = (resume_checkpoint(out, model, opt, rng, cfg, log) if resume
                                         else (0, 0.0, [], []))
    history_stages = stages.begin(history_stages, "detector", cfg, step, out)
    shard_cfg = LandmarkTrainConfig(data_dir=cfg.data_dir, shards=cfg.shards)
    if not cfg.live_shards:
        missing = [k for k in range(cfg.shards) if not (Path(cfg.data_dir) / f"shard_{k:04d}.npz").is_file()]
        if missing:
            raise BadInput(f"{cfg.data_dir}: shards {missing[:5]}... missing (render them with the landmark trainer)")
    cache = ShardCache(existing_shards(shard_cfg))
    faces = ShardFaces(cache)
    faces.refresh()
    if not len(faces):
        raise BadInput(f"{cfg.data_dir}: no shard with head coverage yet")
    look = LookConfig.preset("real", "background,camera")
    es = make_eval_set(cfg.eval_n, 0, True, split="val")
    log(f"detector: {count_params(model):,} params; {len(faces)} faces in {len(cache.paths)} shards; "
        f"{cfg.steps} steps x batch {cfg.batch}")
    model.train()
    t0 = time.time() - wall
    pool = ThreadPoolExecutor(1)
    nxt = pool.submit(training_batch, faces, cfg.batch, rng, look)
    last = None
    with TrainProgress(progress, cfg.steps, step) as bar:
        while step < cfg.steps:
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg, time.time() - t0)
            x, lab, tgt = nxt.result()
            rng_state = rng.bit_generator.state
            nxt = pool.submit(training_batch, faces, cfg.batch, rng, look)
            reg, cls = model(x)
            ls = detector_loss(reg, cls, lab, tgt, cfg.w_box)
            opt.zero_grad(set_to_none=True)
            ls["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            step += 1
            last = {k: float(v.detach()) for k, v in ls.items()}
            bar.update(step, last)
            elapsed = time.time() - t0
            timeout = cfg.max_minutes and elapsed > cfg.max_minutes * 60
            if step % cfg.eval_every == 0 or step == cfg.steps or timeout:
                m = score(predict(model, es.inputs["image"]), es)
                model.train()
                evals.append({"step": step, "minutes": elapsed / 60, **m})
                log(f"step {step}: loss {last['loss']:.3f}; validation AP {m['ap']:.3f}, recall {m['recall']:.3f} "
                    f"at precision {m['precision']:.3f} (threshold {m['threshold']:.2f})")
            if step % cfg.ckpt_every == 0 or step == cfg.steps or timeout:
                history_stages = stages.update(history_stages, step, elapsed - wall)
                save_checkpoint(out, model, opt, step, cfg, {"rng": rng_state, "wall_seconds": elapsed,
                                                             "evals": evals, "stages": history_stages})
                new = [p for p in existing_shards(shard_cfg) if p not in cache.paths] if cfg.live_shards else []
                if new:
                    nxt.result()
                    cache.add(new)
                    faces.refresh()
                    log(f"step {step}: +{len(new)} shard(s), {len(faces)} faces")
            if timeout:
                log(f"time limit reached at step {step}")
                break
    pool.shutdown(wait=True, cancel_futures=True)
    return {"step": step, "wall_seconds": time.time() - t0, "last": last, "evals": evals}


SHIPPED_FIELDS = ("wall_seconds", "evals", "stages")   # provenance kept in the shipped weights
