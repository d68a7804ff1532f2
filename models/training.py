"""What both training loops share: the lr schedule, type-checked ``--set`` overrides, the progress bar,
checkpoints (resumable and shipped) and the parameter count."""
from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path

from models.atomic import atomic_open
from models.errors import BadInput
from models.jsonsafe import json_default


def apply_overrides(cfg, overrides: dict):
    """Set ``key=value`` overrides on a config dataclass, type-checked; ``model.x`` reaches ``cfg.model``.
    An unknown key fails loudly."""
    for key, raw in overrides.items():
        target, name = (cfg.model, key[6:]) if key.startswith("model.") else (cfg, key)
        known = {f.name: f for f in fields(target)}
        if name not in known or name == "model":
            raise BadInput(f"config: unknown key {key!r} (known: {', '.join(sorted(known))})")
        cur = getattr(target, name)
        try:
            val = type(cur)(raw) if not isinstance(cur, bool) else str(raw).lower() in ("1", "true", "yes")
        except (TypeError, ValueError):
            raise BadInput(f"config: {key}={raw!r} is not a {type(cur).__name__}") from None
        setattr(target, name, val)
    return cfg


def lr_at(step: int, cfg, elapsed_s: float = 0.0) -> float:
    """Linear warm-up, then cosine to lr_min over the run's progress: the larger of
    the step fraction and (with ``max_minutes``) the wall-time fraction, so a
    time-budgeted run still anneals fully."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    if cfg.max_minutes:
        t = max(t, elapsed_s / (cfg.max_minutes * 60))
    t = min(1.0, t)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * t))


class TrainProgress:
    """A rich progress bar with the running loss (or nothing when disabled)."""

    def __init__(self, enabled: bool, total: int, start: int):
        self.enabled, self.total, self.start = enabled, total, start

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
            self.p = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                              TextColumn("{task.fields[info]}"))
            self.p.__enter__()
            self.task = self.p.add_task("train", total=self.total, completed=self.start, info="")
        return self

    def update(self, step: int, rec: dict):
        if self.enabled and (step % 10 == 0 or step == self.total):
            info = " ".join(f"{k} {v:.4g}" for k, v in rec.items())
            self.p.update(self.task, completed=step, info=info)

    def __exit__(self, *exc):
        if self.enabled:
            self.p.__exit__(*exc)


class StopRequest:
    """SIGTERM / SIGINT ask a training loop to stop at the end of its current step, after a checkpoint, instead
    of dying with up to ``ckpt_every`` steps unsaved: ``kill PID`` pauses a background training (to time
    something on a quiet machine) and the same command resumes it, losing nothing. ``requested`` is the flag
    the loop reads; the previous handlers are restored on exit. A second signal stops at once."""

    SIGNALS = ("SIGTERM", "SIGINT")

    def __init__(self, log=print):
        self.requested, self.log, self._old = False, log, {}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.log("stop requested: checkpointing after this step (a second signal stops at once)")

    def __enter__(self) -> "StopRequest":
        import signal
        import threading
        if threading.current_thread() is threading.main_thread():   # handlers can only be set there
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        import signal
        for sig, old in self._old.items():
            signal.signal(sig, old)


def count_params(m) -> int:
    """Parameters of a torch module."""
    return sum(p.numel() for p in m.parameters())


def save_checkpoint(path: Path, model, opt, step: int, cfg, state: dict) -> None:
    """A resumable checkpoint, written atomically: weights, optimizer, step, the loop's ``state`` (its
    random generators, wall time, stage record, ...) and the resolved config."""
    import torch
    with atomic_open(path) as f:
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict() if opt else None, "step": step,
                    **state, "config": cfg.to_dict()}, f)


SHIPPED_DEFAULTS = {"wall_seconds": None, "evals": [], "stages": []}


def export_weights(ckpt: Path, dst: Path, keep: tuple[str, ...] = ("wall_seconds", "stages"),
                   extra: dict | None = None) -> dict:
    """The shipped form of a training checkpoint: weights, config, step, the ``keep`` provenance fields and
    ``extra`` ones (no optimizer state), written atomically. Returns the shipped fields but the weights, as JSON values."""
    import torch
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    slim = {"model": ck["model"], "config": ck["config"], "step": ck["step"],
            **{k: ck.get(k, SHIPPED_DEFAULTS.get(k)) for k in keep}, **(extra or {})}
    with atomic_open(dst) as f:
        torch.save(slim, f)
    return json.loads(json.dumps({k: v for k, v in slim.items() if k != "model"}, default=json_default))


def average_weights(states: list[dict], weights: list[float] | None = None, ints_from: int = -1) -> dict:
    """Weight-space average of state dicts of one architecture (fine-tunes of the same weights stay in one basin:
    Wortsman et al., 2022): ``sum(w_i x state_i)`` per floating tensor, the plain mean when ``weights`` is None;
    integer tensors (BatchNorm's batch counter) are taken from ``states[ints_from]``."""
    ref = states[ints_from]
    def mix(k: str):
        if weights is None:
            return sum(s[k] for s in states) / len(states)
        return sum(w * s[k] for w, s in zip(weights, states))
    return {k: (mix(k) if t.is_floating_point() else t) for k, t in ref.items()}


def optimizer_step(opt, model, losses: dict, lr: float, max_norm: float) -> dict[str, float]:
    """One optimizer step at learning rate ``lr`` on ``losses["loss"]``, the gradient norm clipped to
    ``max_norm``; returns the losses as floats (the step's record)."""
    import torch
    for group in opt.param_groups:
        group["lr"] = lr
    opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)
    opt.step()
    return {k: float(v.detach()) for k, v in losses.items()}


def module_from_checkpoint(ckpt: Path, build):
    """The eval-mode module of a training checkpoint, built by ``build(config["model"])`` (the checkpoint's own
    architecture); ValueError if the checkpoint does not fit it."""
    import torch
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    try:
        m = build(ck["config"]["model"])
        m.load_state_dict(ck["model"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"{ckpt}: not a checkpoint of this model ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None
    return m.eval()


def resume_checkpoint(out: Path, model, opt, rng, cfg, log=print, rng_key: str = "rng",
                      evals_key: str = "evals") -> tuple[int, float, list, list]:
    """Load a training checkpoint at ``out`` into ``model``, ``opt`` and ``rng`` (a numpy or torch Generator,
    its state under ``rng_key``), in place, and return (step, wall seconds, evals (under ``evals_key``), recorded
    stages); a fresh start when there is none. A checkpoint of another model config is refused: training on would
    silently mix two architectures."""
    import torch
    if not Path(out).exists():
        return 0, 0.0, [], []
    ck = torch.load(out, map_location="cpu", weights_only=False)
    if ck.get("config", {}).get("model") != cfg.model.to_dict():
        raise BadInput(f"{out}: checkpoint has a different model config; use another --out or --no-resume")
    model.load_state_dict(ck["model"])
    if ck.get("optimizer"):
        opt.load_state_dict(ck["optimizer"])
    if hasattr(rng, "set_state"):       # a torch.Generator (the blendshape trainer's sampler)
        rng.set_state(ck[rng_key])
    else:                               # a numpy Generator
        rng.bit_generator.state = ck[rng_key]
    log(f"resumed {out} at step {ck['step']}")
    return ck["step"], ck.get("wall_seconds", 0.0), ck.get(evals_key, []), ck.get("stages", [])


def torch_latency_ms(model, x, runs: int = 50, warmup: int = 5) -> dict[str, float]:
    """p50 / p90 in ms of ``model(x)`` on one torch thread (the model card's reference speed); the process's
    thread count is restored afterwards."""
    import time

    import numpy as np
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.inference_mode():
            for _ in range(warmup):
                model(x)
            ts = []
            for _ in range(runs):
                t = time.perf_counter()
                model(x)
                ts.append((time.perf_counter() - t) * 1e3)
    finally:
        torch.set_num_threads(threads)
    return {"p50": float(np.median(ts)), "p90": float(np.percentile(ts, 90))}
