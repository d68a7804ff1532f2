"""Accuracy on labelled data next to the synthetic MNE: ``--eval-images DIR`` (landmark task: NME on the
51 inner 68-point landmarks, ``models.landmarks.labelled``) and ``--eval-data F.npz`` (blendshape task:
score MAE, ``models.blendshapes.labelled``).

Every variant of the task (and its torch reference) runs on the same labelled inputs in its worker, as for
the synthetic held-out sets; rows get ``real_metric``, ``real_value`` (%, or MAE), ``real_n`` and
``real_source``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from harness.gate.accuracy import Artifact, measure
from harness.stages import TASK_PREFIX, stage_matches


@dataclass
class LabelledSet:
    task: str                   # "landmarks" | "blendshapes": the model family it scores
    metric: str                 # "nme68_inner" (%) | "coef_mae"
    source: str
    es: object                  # models.registry.EvalSet
    score: Callable[[dict, object], dict]

    def applies(self, model: str) -> bool:
        return stage_matches(TASK_PREFIX + self.task, model)      # every registered model of the set's task


def load_sets(eval_images: str | Path | None = None, eval_data: str | Path | None = None) -> list[LabelledSet]:
    out = []
    if eval_images:
        from models.landmarks import labelled as lm
        out.append(LabelledSet("landmarks", "nme68_inner", str(eval_images), lm.load_dir(eval_images), lm.score))
    if eval_data:
        from models.blendshapes import labelled as bs
        out.append(LabelledSet("blendshapes", "coef_mae", str(eval_data), bs.load_npz(eval_data), bs.score))
    return out


def evaluate(variants: list[Artifact], backend_names, sets: list[LabelledSet], models, workdir: Path,
             timeout: float, runtimes_for: Callable | None = None, on_step=None,
             include_reference: bool = True) -> dict[tuple[str, str], dict]:
    """{(variant name, backend): {"real_metric", "real_value", "real_n", "real_source", "real_detail"}} for every
    variant a set applies to, on every backend that loads it (torch references included)."""
    from harness.backends import BACKENDS, backends_for
    runtimes_for = runtimes_for or backends_for
    step = on_step or (lambda _m: None)
    workdir = Path(workdir)
    out: dict[tuple[str, str], dict] = {}
    for k, s in enumerate(sets):
        npz = workdir / f"labelled-{k}.npz"
        np.savez(npz, **{n: np.ascontiguousarray(a, np.float32) for n, a in s.es.inputs.items()})
        mine = [v for v in variants if s.applies(v.model)]
        jobs = [(v, cls) for v in mine for cls in runtimes_for(v.format, backend_names)]
        if include_reference:
            jobs = [(models.reference(m, workdir), BACKENDS["torch"])
                    for m in dict.fromkeys(v.model for v in mine)] + jobs
        for v, cls in jobs:
            b = cls()
            ok, _why = b.available()
            if not ok:
                continue
            step(f"{v.name} on {b.name} (labelled {Path(s.source).name})")
            res, outs = measure(v, b, {"real": npz}, workdir, timeout)
            if outs is None:
                out[(v.name, b.name)] = {"real_metric": s.metric, "real_value": None, "real_source": s.source,
                                         "real_reason": res.get("reason", "")}
                continue
            sc = s.score(outs["real"], s.es)
            value = sc.get("nme", sc.get("mae"))
            out[(v.name, b.name)] = {"real_metric": s.metric, "real_value": value, "real_n": sc["n"],
                                     "real_source": s.source,
                                     "real_detail": {k2: v2 for k2, v2 in sc.items() if k2 not in ("nme", "mae", "n")}}
    return out


METRIC_TITLES = {"nme68_inner": "NME % (51 inner points / outer-eye-corner distance)",
                 "coef_mae": "score MAE (51 expression scores)"}


def report_table(rep: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """The report's table of labelled-data scores per variant x backend beside the synthetic MNE (report.json only)."""
    seen, rows = set(), []
    for r in sorted(rep.get("rows", []), key=lambda r: (r["model"], r["variant"], r["backend"])):
        if r.get("real_metric") is None or (r["variant"], r["backend"]) in seen:
            continue
        seen.add((r["variant"], r["backend"]))
        v = r.get("real_value")
        rows.append([r["model"], r["variant"], r["backend"], METRIC_TITLES.get(r["real_metric"], r["real_metric"]),
                     "–" if v is None else f"{v:.3f}", str(r.get("real_n") or "–"),
                     "–" if r.get("mne_avg") is None else f"{r['mne_avg']:.3f}", Path(r.get("real_source", "")).name])
    if not rows:
        return []
    return [("Labelled data (beside the synthetic MNE)",
             ["model", "variant", "backend", "metric", "value", "n", "synthetic MNE", "source"], rows,
             "labelled images: cropped from their own labels as the tracker crops; NME the 300-W way "
             "(models/landmarks/labelled.py); labelled landmark/score pairs: mean abs error of the scores")]
