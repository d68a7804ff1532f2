"""Frame budget: does a pipeline's p90 fit a device's frame time?

A device profile (``harness/timing/devices.toml``) gives a frame budget in ms (33.3 ms
= 30 FPS on the default profile "this-machine"). A pipeline is a list of models, each
run a stated number of times per frame (``task:landmarks*3``: what ``blendbench run``
does on a picture, the box crop once and the tracked crop mirror averaged; the entry's ``runs``), plus the
app-side pre/post-processing (pick the 146-landmark
subset and lay it out as the model's input; name the 52 outputs and turn the
6D rotation into a matrix), timed by ``harness.pipeline.measure_pre_post_ms``.
Its p90 is the sum of the stage p90s times their runs, a slightly conservative bound
on the p90 of the sum.

Per release (``ours``, or an imported release such as ``mediapipe``: its stages
pair only with each other) x backend x variant kind (``format.precision``) x
threads, with every stage benchmarked ok, one entry:
``{"pipeline", "release", "device", "backend", "variant", "threads", "stages", "runs", "p90_ms",
"pre_post_ms", "budget_ms", "headroom_ms", "fps", "fps_target", "headroom_fps", "passed"}``.

Rows of a backend whose device is emulated (class attribute ``emulated = True``: LiteRT's GPU delegate on
Mesa's llvmpipe, a CPU running the GPU's shaders) are no latency of the device they stand for and stay out of
the budget, unless the device profile says ``count_emulated = true`` (a host whose adapter is the real GPU).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

from harness.stages import stage_matches, stage_runs
from models.errors import BadInput

DEVICES_TOML = Path(__file__).resolve().parent / "devices.toml"


@dataclass(frozen=True)
class DeviceProfile:
    name: str
    budget_ms: float
    fps_target: float
    description: str = ""
    count_emulated: bool = False    # rows of backends flagged ``emulated`` count toward this device's budget


def load_config(path: Path = DEVICES_TOML) -> dict:
    from harness.toml_files import read_toml
    cfg = read_toml(path, "the device profiles")
    profiles = cfg.get("profiles")
    if not isinstance(profiles, dict) or not profiles:
        raise BadInput(f"{path}: no [profiles.<name>] table")
    bad = [k for k, v in profiles.items() if not isinstance(v, dict)]
    if bad:
        raise BadInput(f"{path}: profiles.{bad[0]} must be a table (budget_ms, fps_target, description)")
    if not isinstance(cfg.get("default", ""), str):
        raise BadInput(f"{path}: default must be a profile name (string)")
    pipes = cfg.get("pipelines", {})
    if not isinstance(pipes, dict) or not all(isinstance(v, list) and all(isinstance(m, str) for m in v)
                                               for v in pipes.values()):
        raise BadInput(f"{path}: [pipelines] must map a pipeline name to a list of model names")
    return cfg


def device_profile(name: str | None = None, path: Path = DEVICES_TOML) -> DeviceProfile:
    cfg = load_config(path)
    name = name or cfg.get("default") or next(iter(cfg["profiles"]))
    if name not in cfg["profiles"]:
        raise BadInput(f"{path}: unknown device profile {name!r}; known: {', '.join(sorted(cfg['profiles']))}")
    p = cfg["profiles"][name]
    try:
        if isinstance(p.get("budget_ms"), bool) or isinstance(p.get("fps_target"), bool):
            raise TypeError("a boolean is not a number")
        budget = float(p["budget_ms"])
        fps = float(p.get("fps_target", 1000.0 / budget if budget else 0.0))
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise BadInput(f"{path}: profile {name!r} needs a numeric budget_ms ({e})") from None
    if not (math.isfinite(budget) and budget > 0 and math.isfinite(fps) and fps > 0):
        raise BadInput(f"{path}: profile {name!r}: budget_ms must be > 0 and finite, and fps_target too; "
                       f"got {budget:g} and {fps:g}")
    if not isinstance(p.get("count_emulated", False), bool):
        raise BadInput(f"{path}: profile {name!r}: count_emulated must be true or false")
    return DeviceProfile(name, budget, fps, str(p.get("description", "")), p.get("count_emulated", False))


def pipelines(path: Path = DEVICES_TOML) -> dict[str, list[str]]:
    return {k: list(v) for k, v in load_config(path).get("pipelines", {"blendshapes": ["task:blendshapes"]}).items()}


def emulated_backend(name: str) -> bool:
    """Does the backend of this name run on an emulated device (``emulated`` on its class)?"""
    from harness.backends import BACKENDS
    return bool(getattr(BACKENDS.get(name), "emulated", False))


def variant_kind(row: dict) -> str:
    """``format.precision``: what pairs stages of one pipeline (fp32 ONNX with fp32 ONNX, ...)."""
    return f"{row['format']}.{row['precision']}"


def budget_entries(rows: list[dict], profile: DeviceProfile, pre_post_ms: dict[str, float] | None = None,
             pipeline_defs: dict[str, list[str]] | None = None) -> list[dict]:
    """Budget entries for every pipeline whose stages all have ok rows with a p90."""
    pipeline_defs = pipeline_defs if pipeline_defs is not None else pipelines()
    pre_post_ms = pre_post_ms or {}
    ok: dict[tuple, dict] = {}
    for r in rows:
        if r.get("status") == "ok" and r.get("p90_ms") is not None and (profile.count_emulated
                                                                        or not emulated_backend(r["backend"])):
            ok[(r.get("release") or "ours", r["model"], r["backend"], variant_kind(r), int(r["threads"]))] = r
    out = []
    # one set of pipelines per release: ours, and each imported release (e.g. MediaPipe's models) beside it
    for release in sorted({k[0] for k in ok}, key=lambda x: (x != "ours", x)):
        models = sorted({m for (rel, m, _, _, _) in ok if rel == release})
        for pipe, stages in pipeline_defs.items():
            runs = [stage_runs(s)[1] for s in stages]
            for chosen in itertools.product(*[[m for m in models if stage_matches(s, m)] for s in stages]):
                combos = sorted({(b, k, t) for (rel, m, b, k, t) in ok if rel == release and m == chosen[0]})
                for backend, kind, threads in combos:
                    stage_rows = [ok.get((release, m, backend, kind, threads)) for m in chosen]
                    if any(s is None for s in stage_rows):
                        continue
                    e = _budget_entry(pipe, profile, backend, kind, threads, chosen, stage_rows,
                                      float(pre_post_ms.get(pipe, 0.0)), runs)
                    e["release"] = release
                    if release != "ours" and len(chosen) > 1:
                        e["variant"] = f"{release}.{pipe}.{kind}"
                    out.append(e)
    return out


def _budget_entry(pipe, profile, backend, kind, threads, models, stage_rows, extra, runs=None) -> dict:
    """One budget entry: the stage p90s times their runs plus pre/post-processing against the profile."""
    runs = list(runs or [1] * len(models))
    p90 = sum(float(s["p90_ms"]) * n for s, n in zip(stage_rows, runs)) + extra
    fps = 1000.0 / p90 if p90 > 0 else float("inf")
    return {
        "pipeline": pipe, "device": profile.name, "backend": backend,
        "variant": stage_rows[-1]["variant"] if len(models) == 1 else f"{pipe}.{kind}",
        "threads": threads, "stages": {m: float(s["p90_ms"]) for m, s in zip(models, stage_rows)},
        "runs": dict(zip(models, runs)),
        "p90_ms": round(p90, 4), "pre_post_ms": round(extra, 4), "budget_ms": profile.budget_ms,
        "headroom_ms": round(profile.budget_ms - p90, 4), "fps": round(fps, 2),
        "fps_target": profile.fps_target, "headroom_fps": round(fps - profile.fps_target, 2),
        "passed": p90 <= profile.budget_ms,
    }
