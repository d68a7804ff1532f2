"""What both training loops share: the lr schedule, type-checked ``--set`` overrides, the progress bar."""
from __future__ import annotations

import math
from dataclasses import fields

from models.errors import BadInput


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
