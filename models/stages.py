"""The training history a checkpoint carries: one stage per ``blendbench train`` invocation.

A run that is resumed with other overrides (a longer wall-time budget, another lr, a new data mix)
is a new stage of the same checkpoint. Each stage records where it started and ended, its wall time
and the command that reproduces it (the overrides that differ from the config defaults), so a model
card can list the stages from the checkpoint instead of from memory.
"""
from __future__ import annotations

from dataclasses import asdict, is_dataclass


def overrides(cfg) -> dict[str, object]:
    """The config fields that differ from the defaults, ``model.x`` for the model's own config."""
    default = type(cfg)()
    out = {}
    for key, val in asdict(cfg).items():
        ref = getattr(default, key)
        if is_dataclass(ref):
            out.update({f"model.{k}": v for k, v in val.items() if v != getattr(ref, k)})
        elif val != ref:
            out[key] = val
    return out


def command(model: str, cfg, out=None) -> str:
    args = "".join(f" --set {k}={v}" for k, v in overrides(cfg).items())
    dest = f" --out {out}" if out is not None and str(out) != f"runs/{model}.ckpt" else ""
    return f"blendbench train --model {model}{dest}{args}"


def begin(stages: list[dict], model: str, cfg, step: int, out=None) -> list[dict]:
    """The stage list with a new stage opened at ``step`` (the list is copied, not changed)."""
    return [*stages, {"from_step": step, "to_step": step, "minutes": 0.0, "command": command(model, cfg, out)}]


def update(stages: list[dict], step: int, stage_seconds: float) -> list[dict]:
    """The open (last) stage advanced to ``step`` after ``stage_seconds`` of this invocation."""
    return [*stages[:-1], {**stages[-1], "to_step": step, "minutes": round(stage_seconds / 60, 1)}]


def lines(stages: list[dict]) -> list[str]:
    """Markdown list items: steps, wall minutes, command."""
    return [f"- {s['from_step']:,} -> {s['to_step']:,} ({s['minutes']} min): `{s['command']}`" for s in stages]
