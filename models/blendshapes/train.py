"""Train the blendshape model on streamed synthetic samples (one readable loop, nanoGPT-style).

Loss = w_coef * L2(coefficients) + w_lm * L2(146 landmarks rebuilt from the
predicted vs the true coefficients on the sample's identity and true pose,
in units of the inter-ocular distance) + w_rot * L2(rotation matrices from
the 6D output vs the true rotation). Inputs get Gaussian landmark jitter
(per-sample strength drawn up to ``noise_max`` x the 2.4 %-MNE level), so the
model tolerates a landmark model's error. AdamW, cosine lr ``lr`` -> ``lr_min``
after a linear warm-up. Checkpoints hold the model, optimizer, step, data
generator state and the resolved config, so a run resumes where it stopped.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from models.blendshapes.task import NOISE_SIGMA_IOD
from models.face.data_engine import DataEngine, EngineConfig, shared_engine
from models.errors import BadInput
from models import stages
from models.training import (TrainProgress, apply_overrides, count_params, lr_at, optimizer_step, resume_checkpoint,
                             save_checkpoint)
from models.blendshapes.mixer import BlendshapeMixer, MixerConfig, rotation_from_6d
from models.face.topology import regions146


@dataclass
class TrainConfig:
    model: MixerConfig = field(default_factory=MixerConfig)
    steps: int = 3000
    batch: int = 512
    lr: float = 1e-3
    lr_min: float = 1e-5
    warmup: int = 100
    weight_decay: float = 0.01
    w_coef: float = 10.0
    w_lm: float = 1000.0
    w_rot: float = 1.0
    noise_max: float = 1.25        # max jitter, in multiples of the 2.4 %-MNE noise level
    p_clean: float = 0.25          # share of samples without jitter
    seed: int = 0
    threads: int = 2
    compile: bool = True           # torch.compile fuses the elementwise ops (~2x on CPU)
    ckpt_every: int = 200
    max_minutes: float = 0.0       # stop (and checkpoint) after this wall time; 0 = no limit
    p_isolated: float = 0.15       # share of samples with one shape (or L/R pair) alone: teaches weak shapes
    yaw_deg: float = 45.0          # training yaw range (eval stays at the data engine's +-45)
    init: str = ""                 # start from these weights (fine-tune: fresh optimizer and schedule)
    eval_every: int = 500          # validation MNE every this many steps (0: never)
    val_n: int = 512               # validation samples (task.make_validation_set: its own seed, not the test split)
    pred_dir: str = ""             # pairs of our landmark model's points and true faces (models.blendshapes.predicted)
    p_pred: float = 0.0            # share of each batch drawn from pred_dir, read as our landmark model reads them

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_overrides(cls, overrides: dict) -> "TrainConfig":
        """Type-checked overrides; an unknown key fails loudly. ``model.x`` reaches MixerConfig."""
        return apply_overrides(cls(), overrides)



def train_engine(cfg: TrainConfig) -> DataEngine:
    """The data engine of training: the default one plus isolated shapes and the training yaw range."""
    ec = EngineConfig()
    ec.prior.p_isolated, ec.pose.yaw_deg = cfg.p_isolated, cfg.yaw_deg
    return DataEngine(ec, face=shared_engine().face)


def rot6d_target(r: torch.Tensor) -> torch.Tensor:
    return torch.cat([r[:, :, 0], r[:, :, 1]], 1)


def losses(model, batch, g: torch.Generator, cfg: TrainConfig, given: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """``given``: (k, 146, 2) inputs for the batch's last k samples (a landmark model's points of those faces),
    in place of their jittered true points."""
    eng, reg = shared_engine(), regions146()
    x = batch.landmarks146
    iod = (x[:, reg.left_outer] - x[:, reg.right_outer]).norm(dim=-1)
    n = len(x)
    level = torch.rand(n, generator=g) * cfg.noise_max * (torch.rand(n, generator=g) >= cfg.p_clean)
    x_in = x + torch.randn(x.shape, generator=g) * (level * NOISE_SIGMA_IOD * iod)[:, None, None]
    if given is not None:
        x_in = torch.cat([x_in[:n - len(given)], given])
    coef, rot6 = model(x_in)
    l_coef = ((coef - batch.coeffs) ** 2).mean()
    rebuilt = eng.rebuild146(coef, batch.identity, batch.rotation, batch.translation)
    l_lm = (((rebuilt - x) / iod[:, None, None]) ** 2).sum(-1).mean()
    l_rot = ((rotation_from_6d(rot6) - batch.rotation) ** 2).sum((1, 2)).mean()
    total = cfg.w_coef * l_coef + cfg.w_lm * l_lm + cfg.w_rot * l_rot
    return {"loss": total, "coef": l_coef, "lm": l_lm, "rot": l_rot}


def train(cfg: TrainConfig, out: Path, resume: bool = True, progress: bool = True, log=print) -> dict:
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model = BlendshapeMixer(cfg.model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, wall, history_stages, val = 0, 0.0, [], []
    if cfg.init and not (resume and out.exists()):
        ck = torch.load(cfg.init, map_location="cpu", weights_only=False)
        if ck.get("config", {}).get("model") != cfg.model.to_dict():
            raise BadInput(f"{cfg.init}: weights have a different model config than this run")
        model.load_state_dict(ck["model"])
        log(f"initialised from {cfg.init} (step {ck.get('step')})")
    if resume:
        step, wall, val, history_stages = resume_checkpoint(out, model, opt, gen, cfg, log, rng_key="generator",
                                                            evals_key="validation")
    log(f"model: {count_params(model):,} params; data seed {cfg.seed}; {cfg.steps} steps x batch {cfg.batch}")
    history_stages = stages.begin(history_stages, "blendshapes", cfg, step, out)
    eng = train_engine(cfg)
    pairs = None
    if cfg.p_pred:
        from models.blendshapes.predicted import load_pairs
        pairs = load_pairs(cfg.pred_dir)
        log(f"mixing in {len(pairs['pred146'])} landmark-model pairs from {cfg.pred_dir}, {cfg.p_pred:.0%} of each batch")
    model.train()
    fwd = torch.compile(model) if cfg.compile else model
    t0 = time.time() - wall
    history = []
    ctx = TrainProgress(progress, cfg.steps, step)
    with ctx as bar:
        while step < cfg.steps:
            lr = lr_at(step, cfg, time.time() - t0)
            k = int(round(cfg.p_pred * cfg.batch)) if pairs is not None else 0
            batch = eng.sample(cfg.batch - k, gen)
            given = None
            if k:
                batch, given = with_pairs(batch, pairs, torch.randint(0, len(pairs["pred146"]), (k,), generator=gen))
            rec = optimizer_step(opt, model, losses(fwd, batch, gen, cfg, given), lr, max_norm=1.0)
            step += 1
            history.append(rec)
            bar.update(step, rec)
            elapsed = time.time() - t0
            timeout = cfg.max_minutes and elapsed > cfg.max_minutes * 60
            if cfg.eval_every and (step % cfg.eval_every == 0 or step == cfg.steps):
                val.append({"step": step, **validation_mne(model, cfg)})
                log(f"step {step}: validation MNE clean {val[-1]['clean']:.3f} % / noisy {val[-1]['noisy']:.3f} %")
            if step % cfg.ckpt_every == 0 or step == cfg.steps or timeout:
                history_stages = stages.update(history_stages, step, elapsed - wall)
                save_checkpoint(out, model, opt, step, cfg,
                                {"generator": gen.get_state(), "wall_seconds": elapsed, "stages": history_stages,
                                 "validation": val})
            if timeout:
                log(f"time limit reached at step {step}")
                break
    return {"step": step, "wall_seconds": time.time() - t0, "last": history[-1] if history else None,
            "first": history[0] if history else None, "validation": val}


def with_pairs(batch, pairs: dict, idx: torch.Tensor):
    """``batch`` with the pairs ``idx`` appended (their true points, coefficients, identity and pose), and those
    pairs' landmark-model points (the inputs ``losses`` gives them)."""
    import dataclasses
    ext = {f.name: torch.cat([getattr(batch, f.name), pairs[f.name][idx].to(getattr(batch, f.name).dtype)])
           for f in dataclasses.fields(batch) if f.name in pairs}
    return dataclasses.replace(batch, **ext), pairs["pred146"][idx]


@torch.no_grad()
def validation_mne(model, cfg: TrainConfig) -> dict:
    """MNE avg (%) on the validation split (clean and noisy), the training monitor; the model is put back
    in train mode. The split has its own seed (``task.VALIDATION_SEED_OFFSET``): stage choices made on this
    curve leave the test split (model card, Table 1) untouched."""
    from models.blendshapes.task import make_validation_set, score
    model.eval()
    out = {}
    for name, noisy in (("clean", False), ("noisy", True)):
        es = make_validation_set(cfg.val_n, cfg.seed, noisy)
        coef = model(torch.from_numpy(es.inputs["landmarks"]))[0].numpy()
        out[name] = float(score({"blendshapes": coef}, es)["avg"])
    model.train()
    return out


SHIPPED_FIELDS = ("wall_seconds", "stages")      # provenance kept in the shipped weights (models.training.export_weights)
