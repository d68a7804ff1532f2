"""The release A/B's accuracy: both files on the same held-out samples, paired per-sample differences.

Per changed file (once, on the first A/B backend and thread count of its rows): the release's file and the
current one run the same held-out samples (clean and noisy sets, ``n`` each, the bench's seed) in workers,
and so does the task's torch fp32 on its shipped weights (the common reference). A sample's error is the mean
absolute difference of the file's first output (coefficients, landmarks, box regressors) from the reference's;
the paired differences B - A get a percentile bootstrap interval (:func:`harness.imports.ratios.paired_mean_ci`)
read against ± ``REL_MARGIN`` of A's mean error (floor ``ABS_FLOOR``): WORSE above, BETTER below, SAME inside,
UNKNOWN across an edge. A retrained model whose float weights moved is compared against today's float model,
which favours the current file: its accuracy against the truth is the bench rows' MNE.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.backends import BACKENDS
from harness.gate.accuracy import Artifact, eval_sets, measure, write_eval_npz
from harness.imports.ratios import interval_verdict, paired_mean_ci

REL_MARGIN = 0.2        # B's mean per-sample error within ±20 % of A's: SAME
ABS_FLOOR = 1e-6        # the margin's floor, for a file whose error is ~0 (fp32 against its own float model)
WORDS = {"worse": "WORSE", "better": "BETTER", "same": "SAME", "unknown": "UNKNOWN"}


def per_sample_error(ref: dict, out: dict, name: str) -> np.ndarray:
    """Mean |out - ref| of output ``name`` per sample over the sets, in set order. Pure."""
    errs = []
    for s in ref:
        d = np.abs(np.asarray(out[s][name], np.float64) - np.asarray(ref[s][name], np.float64))
        errs.append(d.reshape(len(d), -1).mean(axis=1))
    return np.concatenate(errs)


def judge_errors(err_a: np.ndarray, err_b: np.ndarray, seed: int = 0) -> dict:
    """The paired comparison of two files' per-sample errors (same samples, same order). Pure."""
    ci = paired_mean_ci(list(err_a), list(err_b), seed=seed)
    margin = max(ABS_FLOOR, REL_MARGIN * float(np.mean(err_a)))
    out = {"error_a": float(np.mean(err_a)), "error_b": float(np.mean(err_b)), "delta": ci["delta"],
           "lo": ci["lo"], "hi": ci["hi"], "samples": ci["n"], "margin": margin}
    out["verdict"] = "UNKNOWN" if ci["lo"] is None else WORDS[interval_verdict(ci["lo"], ci["hi"], -margin, margin)]
    return out


def _artifact(row: dict, side: str) -> Artifact:
    import dataclasses
    v = row["art_a" if side == "A" else "art_b"]
    return dataclasses.replace(v, name=f"{side}:{v.name}")


def accuracy_ab(rows: list[dict], models, n: int, seed: int, work: Path, timeout: float,
                thresholds: dict | None = None) -> None:
    """Set ``row["accuracy"]`` on every timed row (identical files: none needed)."""
    refs: dict = {}
    done: dict = {}
    for row in rows:
        if row["identical"]:
            continue
        if row["variant"] in done:
            row["accuracy"] = done[row["variant"]]
            continue
        spec = models.spec(row["model"])
        if row["model"] not in refs:
            sets = eval_sets(spec, n, seed)
            npz = write_eval_npz(sets, work, f"{row['model']}-ab-acc")
            res, out = measure(models.reference(row["model"], work), BACKENDS["torch"](), npz, work, timeout)
            refs[row["model"]] = (npz, out, res.get("reason"))
        npz, ref, why = refs[row["model"]]
        if ref is None:
            done[row["variant"]] = row["accuracy"] = {"verdict": "UNKNOWN", "note": f"reference failed: {why}"}
            continue
        outs = {}
        for side in ("A", "B"):
            res, outs[side] = measure(_artifact(row, side), BACKENDS[row["backend"]](), npz, work, timeout)
            if outs[side] is None:
                done[row["variant"]] = row["accuracy"] = {"verdict": "UNKNOWN",
                                                          "note": f"{side} failed: {res.get('reason')}"}
                break
        else:
            name = spec.outputs[0].name
            acc = judge_errors(per_sample_error(ref, outs["A"], name), per_sample_error(ref, outs["B"], name), seed)
            acc.update(output=name, backend=row["backend"])
            done[row["variant"]] = row["accuracy"] = acc
