"""Train the landmark model on rendered faces (one readable loop, as models/blendshapes/train.py).

Data: shards of clean renders cached on disk (``data_dir/shard_XXXX.npz``:
JPEG q95 images, 478 true landmarks), each shard drawn from its own seed
``(seed, index)`` so a cache is reproducible and can grow. Every step draws a
batch from the cache and applies the random artefacts and crop jitter of
:mod:`models.landmarks.appearance` on the fly, so one render is seen under many
cameras. ``look=real`` renders the shards with the realism factors of
``LookConfig.preset("real", factors)`` and draws hair, hats, glasses and occluders on the fly;
``wide_poses`` renders every other shard at yaw +-75, pitch and roll +-45 deg.
The training curve is scored every ``eval_every`` steps on the VALIDATION split
(``models.landmarks.task.make_eval_set(..., split="val")``: its own seeds, apart
from the test split the model card reports).

Loss: the mean Euclidean 2D distance per landmark divided by the true
inter-ocular distance (the MNE itself, differentiable), with the 146 points the
blendshape model reads counted twice, plus ``w_z`` x L1 of the relative depth
(/IOD). Why not L2: squared error over-weights the few far-off points early
on and under-weights the last pixel later; the per-point distance has a
constant-size gradient like L1 (and wing loss' linear part), is isotropic in
x/y unlike L1, and is exactly the reported metric. Wing loss would further
boost sub-pixel errors, which an under-trained run never reaches.

AdamW with warm-up + cosine (``models.blendshapes.train.lr_at``, wall-time aware);
checkpoints hold model, optimizer, step, sampler state and the resolved
config, so ``train`` resumes where it stopped.
"""
from __future__ import annotations

import re
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from models import stages
from models.atomic import atomic_open
from models.landmarks.appearance import LookConfig, degrade, jitter_matrix, render_samples
from models.landmarks.occluders import occlude
from models.errors import BadInput
from models.landmarks.network import LandmarkConfig, flops
from models.landmarks.network_v2 import build_network
from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, subset146
from models.landmarks.tracking import jittered_align_matrix, warp
from models.training import (StopRequest, TrainProgress, apply_overrides, count_params, lr_at, optimizer_step,
                             resume_checkpoint, save_checkpoint)

SHARD_SEED_STRIDE = 7919      # training shard k of seed s: generator seed s * stride + k (< 1e6, clear of eval seeds)
WIDE_POSE = dict(yaw_deg=75.0, pitch_deg=45.0, roll_deg=45.0)


@dataclass
class LandmarkTrainConfig:
    MODEL_NAME = "landmarks"       # the `blendbench train --model` name its recorded stage commands carry
    model: LandmarkConfig = field(default_factory=LandmarkConfig)
    steps: int = 4000
    batch: int = 32
    lr: float = 2e-3
    lr_min: float = 2e-5
    warmup: int = 100
    weight_decay: float = 1e-4
    w_z: float = 0.1
    w_aperture: float = 0.0        # x the error of the eye and inner-lip openings (APERTURE_PAIRS) / IOD: a point loss
                                   # lets a blink's lids stay half open (closed eyes: gap 5.9 vs 2.9 % IOD, research/apertures.py)
    seed: int = 0
    threads: int = 2
    data_dir: str = "runs/landmark_shards"
    shards: int = 16               # shards the cache must hold before training starts
    shard_size: int = 500
    eval_every: int = 250
    eval_n: int = 64
    ckpt_every: int = 100
    max_minutes: float = 0.0       # stop (and checkpoint) after this wall time; 0 = no limit
    p_tracked: float = 0.0         # share of batch samples on tracked crops (models.landmarks.tracking), the rest box crops
    look: str = "plain"            # LookConfig preset of the shards and the on-the-fly artefacts: plain | real
    factors: str = "all"           # with look=real: which realism factors (LookConfig.FACTORS, comma-separated)
    wide_poses: bool = False       # odd shards rendered at WIDE_POSE (the others at the data engine's poses)
    p_teeth: float = 0.0           # share of shard faces whose mouth is a teeth-baring smile (PriorConfig.p_teeth)
    init: str = ""                 # weights to start from at step 0 (e.g. the shipped models/landmarks/weights/landmarks.pt)
    live_shards: bool = False      # train on the shards already in data_dir (another process renders the rest) and
                                   # take in new ones at every checkpoint, up to ``shards``
    p_plain: float = 0.0           # with look=real: share of each batch drawn from plain-look shards (plain_dir), so
                                   # a realism fine-tune keeps seeing the render domain it was trained on
    plain_dir: str = "runs/landmark_shards"
    plain_shards: int = 4          # plain shards 0..n-1 (rendered if missing; seed (seed, k) as the original run's)

    def look_config(self) -> LookConfig:
        return LookConfig.preset(self.look, self.factors)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_overrides(cls, overrides: dict) -> "LandmarkTrainConfig":
        """Type-checked ``--set`` overrides (``model.x`` reaches LandmarkConfig)."""
        return apply_overrides(cls(), overrides)


# ---- the render cache -----------------------------------------------------------------------
def shard_path(data_dir: Path, index: int) -> Path:
    return Path(data_dir) / f"shard_{index:04d}.npz"


def shard_engine(wide: bool = False, p_teeth: float = 0.0):
    """The data engine a shard draws from: the shared one, or one at WIDE_POSE (yaw +-75, pitch and roll +-45 deg)
    and / or with ``p_teeth`` of the faces given a teeth-baring smile, on the shared face model."""
    from models.face.data_engine import DataEngine, EngineConfig, PoseConfig, PriorConfig, shared_engine
    if not wide and not p_teeth:
        return shared_engine()
    pose = PoseConfig(**WIDE_POSE) if wide else PoseConfig()
    return DataEngine(EngineConfig(pose=pose, prior=PriorConfig(p_teeth=p_teeth)), shared_engine().face)


def wide_engine():
    """The data engine at WIDE_POSE, on the shared face model."""
    return shard_engine(wide=True)


def render_shard(path: Path, index: int, size: int, seed: int, renderer=None, look: LookConfig | None = None,
                 wide: bool = False, p_teeth: float = 0.0) -> Path:
    """Render ``size`` clean samples of seed ``(seed, index)`` into one shard file (atomic); ``wide``: at WIDE_POSE;
    ``p_teeth``: that share of the faces with a teeth-baring smile."""
    from models.landmarks.renderer import Renderer
    g = torch.Generator().manual_seed(seed * SHARD_SEED_STRIDE + index)
    rng = np.random.default_rng([seed, index])
    batch = shard_engine(wide, p_teeth).sample(size, g, full=True)
    own = renderer is None
    renderer = renderer or Renderer()
    try:
        imgs, lms, alphas = render_samples(renderer, batch, rng, look, augment=False, alpha=True)
    finally:
        if own:
            renderer.release()
    enc = [cv2.imencode(".jpg", im[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].reshape(-1) for im in imgs]
    offsets = np.cumsum([0] + [len(e) for e in enc]).astype(np.int64)
    # the head's coverage (PNG): lets the face detector's training paste the face onto other pictures
    enc_a = [cv2.imencode(".png", a)[1].reshape(-1) for a in alphas]
    alpha_offsets = np.cumsum([0] + [len(e) for e in enc_a]).astype(np.int64)
    with atomic_open(path) as f:
        np.savez(f, jpeg=np.concatenate(enc), offsets=offsets, landmarks=lms.astype(np.float32),
                 alpha_png=np.concatenate(enc_a), alpha_offsets=alpha_offsets,
                 seed=np.array([seed, index]), look=np.array(repr(look or LookConfig())), wide=np.array(wide),
                 p_teeth=np.array(p_teeth))
    return Path(path)


def stored_render_key(look_repr: str) -> dict[str, str]:
    """``LookConfig.render_key()`` of the look a shard stored as its repr (fields it predates: the default's)."""
    default = LookConfig().render_key()
    found = {k: m.group(1) for k in LookConfig.RENDER_FIELDS if (m := re.search(rf"\b{k}=([^,)]+)", look_repr))}
    return {**default, **found}


def ensure_look(paths: list[Path], cfg: LandmarkTrainConfig) -> None:
    """Refuse shards rendered with another look than ``cfg``'s. Only the fields rendering depends on count:
    the artefacts and overlays are drawn per batch, so e.g. plain shards serve a hair-only or camera-only run."""
    want = {**cfg.look_config().render_key(), "p_teeth": cfg.p_teeth}
    for p in paths:
        with np.load(p) as z:
            got = stored_render_key(str(z["look"])) if "look" in z else LookConfig().render_key()
            got["p_teeth"] = float(z["p_teeth"]) if "p_teeth" in z else 0.0
        diff = {k: (got[k], want[k]) for k in want if got[k] != want[k]}
        if diff:
            what = ", ".join(f"{k} {a} (wanted {b})" for k, (a, b) in diff.items())
            raise BadInput(f"{p}: rendered with another look: {what}; use another data_dir for look={cfg.look}")


def ensure_shards(cfg: LandmarkTrainConfig, log=print) -> list[Path]:
    """Render the missing shards 0..cfg.shards-1 (a shard is one file: an interrupted run loses at most one)."""
    paths = [shard_path(Path(cfg.data_dir), k) for k in range(cfg.shards)]
    missing = [k for k, p in enumerate(paths) if not p.is_file()]
    ensure_look([p for p in paths if p.is_file()], cfg)
    look = cfg.look_config()
    if missing:
        from models.landmarks.renderer import Renderer
        log(f"rendering {len(missing)} shard(s) x {cfg.shard_size} into {cfg.data_dir}")
        with Renderer() as r:
            for k in missing:
                t0 = time.time()
                render_shard(paths[k], k, cfg.shard_size, cfg.seed, r, look, cfg.wide_poses and k % 2 == 1,
                             cfg.p_teeth)
                log(f"  shard {k}: {cfg.shard_size} renders in {time.time() - t0:.0f} s")
    return paths


def plain_cache(cfg: LandmarkTrainConfig, log=print) -> "ShardCache | None":
    """The plain-look shards a look=real run mixes in (``p_plain`` > 0), else None."""
    if cfg.p_plain <= 0:
        return None
    if cfg.look == "plain":
        raise BadInput("p_plain: only with look=real (the shards are plain already)")
    plain = LandmarkTrainConfig(data_dir=cfg.plain_dir, shards=cfg.plain_shards, shard_size=cfg.shard_size,
                                seed=cfg.seed)
    return ShardCache(ensure_shards(plain, log))


def mixed_batch(cache: "ShardCache", plain: "ShardCache | None", cfg: LandmarkTrainConfig, rng: np.random.Generator,
                look: LookConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of ``cfg.batch``: a binomial share ``p_plain`` from the plain shards (plain artefacts), the rest
    from ``cache`` (``look``'s artefacts); without plain shards exactly ``cache.batch`` (same random stream)."""
    if plain is None:
        return cache.batch(cfg.batch, rng, look, cfg.p_tracked)
    n_plain = int(rng.binomial(cfg.batch, cfg.p_plain))
    parts = [c.batch(n, rng, lk, cfg.p_tracked) for c, n, lk in
             ((cache, cfg.batch - n_plain, look), (plain, n_plain, LookConfig())) if n]
    return torch.cat([x for x, _ in parts]), torch.cat([y for _, y in parts])


def existing_shards(cfg: LandmarkTrainConfig) -> list[Path]:
    """The complete shard files among 0..cfg.shards-1 (a shard is written atomically)."""
    return [p for p in (shard_path(Path(cfg.data_dir), k) for k in range(cfg.shards)) if p.is_file()]


class ShardCache:
    """All shards in memory as JPEG bytes; batches are decoded and augmented on demand."""

    def __init__(self, paths: list[Path]):
        self.jpeg, self.offsets, self.landmarks, self.alpha, self.paths = [], [], [], [], []
        self.index = []
        self.add(paths)

    def add(self, paths: list[Path]) -> None:
        for p in paths:
            try:
                with np.load(p) as z:
                    self.jpeg.append(z["jpeg"])
                    self.offsets.append(z["offsets"])
                    self.landmarks.append(z["landmarks"])
                    self.alpha.append((z["alpha_png"], z["alpha_offsets"]) if "alpha_png" in z else None)
            except (OSError, KeyError, ValueError) as e:
                raise BadInput(f"{p}: not a readable landmark shard ({e}); delete it to re-render") from None
            s = len(self.landmarks) - 1
            self.index += [(s, i) for i in range(len(self.landmarks[s]))]
            self.paths.append(Path(p))

    def coverage(self, k: int) -> np.ndarray | None:
        """(H, W) uint8 head coverage of sample ``k`` (None for shards rendered before it was stored)."""
        s, i = self.index[k]
        if self.alpha[s] is None:
            return None
        png, o = self.alpha[s]
        return cv2.imdecode(png[o[i]:o[i + 1]], cv2.IMREAD_GRAYSCALE)

    def __len__(self) -> int:
        return len(self.index)

    def image(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        s, i = self.index[k]
        o = self.offsets[s]
        img = cv2.imdecode(self.jpeg[s][o[i]:o[i + 1]], cv2.IMREAD_COLOR)[..., ::-1]
        return np.ascontiguousarray(img), self.landmarks[s][i]

    def batch(self, n: int, rng: np.random.Generator, look: LookConfig,
              p_tracked: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        xs, ys = [], []
        for k in rng.integers(0, len(self), n):
            img, lm = self.image(int(k))
            tracked = p_tracked > 0 and rng.random() < p_tracked    # no draw at 0: older stages' streams hold
            img = occlude(img, lm, rng, look)
            m = jittered_align_matrix(lm, rng) if tracked else jitter_matrix(rng, img.shape[0], look)
            img, lm = warp(img, lm, m)
            iod = float(np.linalg.norm(lm[LEFT_EYE_OUTER, :2] - lm[RIGHT_EYE_OUTER, :2]))
            xs.append(degrade(img, rng, look, iod))
            ys.append(lm)
        x = torch.from_numpy(np.stack(xs)).float().div_(255.0)
        return x, torch.from_numpy(np.stack(ys))


# ---- loss and metric ------------------------------------------------------------------------
def aperture_error(pred: torch.Tensor, true: torch.Tensor, iod: torch.Tensor) -> torch.Tensor:
    """(N, pairs): distance between the predicted and the true opening vectors (upper - lower) / IOD."""
    from models.face.topology import APERTURE_PAIRS
    up, lo = (torch.as_tensor([p[k] for g in APERTURE_PAIRS.values() for p in g]) for k in (0, 1))
    gap = lambda x: x[:, up, :2] - x[:, lo, :2]  # noqa: E731
    return (gap(pred) - gap(true)).norm(dim=-1) / iod[:, None]


def landmark_loss(pred: torch.Tensor, true: torch.Tensor, w_z: float, w_aperture: float = 0.0) -> dict[str, torch.Tensor]:
    iod = (true[:, LEFT_EYE_OUTER, :2] - true[:, RIGHT_EYE_OUTER, :2]).norm(dim=-1).clamp_min(1.0)
    d = (pred[..., :2] - true[..., :2]).norm(dim=-1) / iod[:, None]
    sub = torch.as_tensor(subset146())
    l_xy = d.mean() + d[:, sub].mean()
    l_z = ((pred[..., 2] - true[..., 2]).abs() / iod[:, None]).mean()
    out = {"loss": l_xy + w_z * l_z, "xy": l_xy, "z": l_z, "mne146": 100 * d[:, sub].mean()}
    if w_aperture:
        out["aperture"] = aperture_error(pred, true, iod).mean()
        out["loss"] = out["loss"] + w_aperture * out["aperture"]
    return out


def heldout_mne(model, es) -> dict[str, float]:
    from models.landmarks.task import predict, score
    return score({"landmarks": predict(model, es.inputs["image"])}, es)


def train(cfg: LandmarkTrainConfig, out: Path, resume: bool = True, progress: bool = True, log=print) -> dict:
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model = build_network(cfg.model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, 1 << 20])
    step, wall, evals, history_stages = (resume_checkpoint(out, model, opt, rng, cfg, log) if resume
                                         else (0, 0.0, [], []))
    history_stages = stages.begin(history_stages, cfg.MODEL_NAME, cfg, step, out)
    if cfg.live_shards:
        ensure_look(existing_shards(cfg), cfg)
        cache = ShardCache(existing_shards(cfg))
        if not len(cache):
            raise BadInput(f"live_shards: no shard in {cfg.data_dir} yet")
        log(f"live shards: {len(cache.paths)} of {cfg.shards} in {cfg.data_dir}")
    else:
        cache = ShardCache(ensure_shards(cfg, log))
    plain = plain_cache(cfg, log)
    if plain is not None:
        log(f"mixing in plain renders: {len(plain)} from {cfg.plain_dir}, {100 * cfg.p_plain:.0f} % of each batch")
    if step == 0 and cfg.init:
        from models.registry import load_checkpoint_module
        try:
            model.load_state_dict(load_checkpoint_module(Path(cfg.init), lambda: build_network(cfg.model)).state_dict())
        except (FileNotFoundError, ValueError) as e:
            raise BadInput(f"init={cfg.init}: {e}") from None
        log(f"started from the weights of {cfg.init}")
    elif step == 0:   # start from the mean shape of the cache: the head only has to learn the offsets
        with torch.no_grad():
            mean = torch.from_numpy(np.concatenate(cache.landmarks).mean(0))
            model.fc.bias.copy_(((mean - model.offset) / model.scale).reshape(-1))
    from models.landmarks.task import make_eval_set
    es = make_eval_set(cfg.eval_n, 0, False, split="val")
    log(f"model: {count_params(model):,} params, {flops(model) / 1e6:.0f} MFLOPs; cache {len(cache)} renders "
        f"(data seed {cfg.seed}); {cfg.steps} steps x batch {cfg.batch}")
    look = cfg.look_config()
    model.train()
    t0 = time.time() - wall
    history = []
    pool = ThreadPoolExecutor(1)      # the next batch is decoded/augmented (cv2 frees the GIL) while torch trains
    nxt = pool.submit(mixed_batch, cache, plain, cfg, rng, look)
    with TrainProgress(progress, cfg.steps, step) as bar, StopRequest(log) as stop:
        while step < cfg.steps:
            lr = lr_at(step, cfg, time.time() - t0)
            x, y = nxt.result()
            rng_state = rng.bit_generator.state        # sampler state before the batch after this one
            nxt = pool.submit(mixed_batch, cache, plain, cfg, rng, look)
            (pred,) = model(x)
            rec = optimizer_step(opt, model, landmark_loss(pred, y, cfg.w_z, cfg.w_aperture), lr, max_norm=5.0)
            step += 1
            history.append(rec)
            bar.update(step, rec)
            elapsed = time.time() - t0
            timeout = cfg.max_minutes and elapsed > cfg.max_minutes * 60
            if step % cfg.eval_every == 0 or step == cfg.steps or timeout:
                m = heldout_mne(model, es)
                model.train()
                evals.append({"step": step, "minutes": elapsed / 60, **m})
                log(f"step {step}: validation MNE lips {m['lips']:.2f} eyes {m['eyes']:.2f} avg {m['avg']:.2f} %")
            if step % cfg.ckpt_every == 0 or step == cfg.steps or timeout or stop.requested:
                history_stages = stages.update(history_stages, step, elapsed - wall)
                save_checkpoint(out, model, opt, step, cfg,
                                {"rng": rng_state, "wall_seconds": elapsed, "evals": evals, "stages": history_stages})
                new = [p for p in existing_shards(cfg) if p not in cache.paths] if cfg.live_shards else []
                if new:
                    ensure_look(new, cfg)
                    nxt.result()                       # the batch in flight reads the cache: let it finish first
                    cache.add(new)
                    log(f"step {step}: +{len(new)} shard(s), {len(cache.paths)} in all")
            if timeout:
                log(f"time limit reached at step {step}")
                break
            if stop.requested:
                log(f"stopped at step {step}, checkpoint saved: the same command resumes")
                break
    pool.shutdown(wait=True, cancel_futures=True)
    return {"step": step, "wall_seconds": time.time() - t0, "last": history[-1] if history else None,
            "first": history[0] if history else None, "evals": evals}


SHIPPED_FIELDS = ("wall_seconds", "evals", "stages", "interpolation")   # provenance kept in the shipped weights
