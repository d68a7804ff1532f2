"""Pipeline stages by name: a stage names one registered model, or every registered model of a task
(``task:<task>``), optionally with how many times a frame runs it (``task:landmarks*3``: the box crop once, the
tracked crop mirror averaged). The budget, the labelled sets and the baseline ratios all pick rows this way."""
from __future__ import annotations

TASK_PREFIX = "task:"                # a pipeline stage "task:<task>": every registered model of that task


def stage_runs(stage: str) -> tuple[str, int]:
    """(stage name, runs per frame) of a stage spec: ``task:landmarks*3`` -> (``task:landmarks``, 3); no ``*N``: 1."""
    name, sep, n = stage.rpartition("*")
    if not sep:
        return stage, 1
    if not n.isdigit() or int(n) < 1:
        raise ValueError(f"pipeline stage {stage!r}: the runs after '*' must be a whole number >= 1")
    return name, int(n)


def stage_matches(stage: str, model: str) -> bool:
    """A stage names one registered model exactly ("blendshapes" is the shipped model, never
    ``blendshapes-tiny``), or every registered model of a task as ``task:<task>`` ("task:blendshapes" is
    ``blendshapes`` and ``blendshapes-tiny``: models whose ModelSpec.task is "blendshapes")."""
    stage = stage_runs(stage)[0]
    if stage.startswith(TASK_PREFIX):
        return model_task(model) == stage[len(TASK_PREFIX):]
    return model == stage


def stage_task(stage: str) -> str | None:
    """The task a stage runs: its ``task:<task>``, or the task of the model it names."""
    stage = stage_runs(stage)[0]
    return stage[len(TASK_PREFIX):] if stage.startswith(TASK_PREFIX) else model_task(stage)


def model_task(model: str) -> str | None:
    """The task of a registered model (None for a name the registry does not know)."""
    from models.registry import get_model
    try:
        return get_model(model).task or None
    except KeyError:
        return None
