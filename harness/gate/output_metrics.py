"""Per-output task metrics of a variant vs its reference, each in the output's own units. Pure.

An output's ``kind`` (``models.registry.TensorSpec.kind``) says what its numbers are:

* ``coefficients`` (N, K), one value per label (the 52 blendshapes): the absolute error per
  coefficient, its p99 over samples, then the worst coefficient: ``coef_p99`` (and which label),
  ``coef_max``. A mean over 52 coefficients (or a ΔMNE over 146 points) hides one coefficient
  that jumps by 0.5: an avatar's eyelid snapping shut.
* ``rotation6d`` (N, 6): the geodesic angle between the variant's and the reference's rotation
  matrices (Gram-Schmidt of the two columns, as ``models.blendshapes.mixer.rotation_from_6d``),
  in degrees: ``rot_mean_deg``, ``rot_p99_deg``, ``rot_max_deg``. ΔMNE never sees this output.
* ``points`` (N, P, 2 or 3) in pixels: the 2D distance per point, ``point_p99_px`` (p99 over
  samples x points), ``point_mean_px``, ``point_max_px``.
* anything else: ``value_p99`` / ``value_max`` of the absolute difference.

A model with two outputs of one kind gets the worse of the two (``worst`` says which). Non-finite
outputs give NaN metrics, which fail every bound.
"""
from __future__ import annotations

import numpy as np

# metric -> (kind, unit); every metric is bounded from above (value <= bound)
METRICS = {
    "coef_p99": ("coefficients", ""), "coef_max": ("coefficients", ""),
    "rot_mean_deg": ("rotation6d", "°"), "rot_p99_deg": ("rotation6d", "°"), "rot_max_deg": ("rotation6d", "°"),
    "point_p99_px": ("points", " px"), "point_mean_px": ("points", " px"), "point_max_px": ("points", " px"),
    "value_p99": ("", ""), "value_max": ("", ""),
}
PERCENTILE = 99.0
EVAL_SETS = ("clean", "noisy")       # the held-out sets every variant is measured on


def rotation_matrices(r6: np.ndarray) -> np.ndarray:
    """(N, 6) -> (N, 3, 3): columns b1, b2, b1 x b2 (Gram-Schmidt of (r0, r1, r2), (r3, r4, r5))."""
    r6 = np.asarray(r6, np.float64).reshape(-1, 6)
    a1, a2 = r6[:, :3], r6[:, 3:]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=1, keepdims=True), 1e-12)
    a2 = a2 - (b1 * a2).sum(1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=1, keepdims=True), 1e-12)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=2)


def rotation_angle_deg(r6_a: np.ndarray, r6_b: np.ndarray) -> np.ndarray:
    """(N,) geodesic angle between two sets of 6D rotations, degrees."""
    ra, rb = rotation_matrices(r6_a), rotation_matrices(r6_b)
    cos = (np.einsum("nij,nij->n", ra, rb) - 1.0) / 2.0         # trace(Ra^T Rb) = 1 + 2 cos(theta)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _nan_if_bad(a: np.ndarray, b: np.ndarray) -> bool:
    return not (np.isfinite(a).all() and np.isfinite(b).all())


def metrics_of_output(kind: str, ref: np.ndarray, out: np.ndarray, labels=()) -> dict:
    """The metrics of one output (module docstring); ``detail`` holds what a report names."""
    ref, out = np.asarray(ref, np.float64), np.asarray(out, np.float64)
    n = len(ref)
    bad = _nan_if_bad(ref, out) or ref.shape != out.shape
    nan = float("nan")
    if kind == "coefficients":
        if bad:
            return {"coef_p99": nan, "coef_max": nan, "detail": {"worst": None}}
        d = np.abs(out - ref).reshape(n, -1)
        per = np.percentile(d, PERCENTILE, axis=0)
        k = int(np.argmax(per))
        top = np.argsort(-per)[:3]
        name = lambda i: labels[i] if i < len(labels) else f"#{i}"  # noqa: E731
        return {"coef_p99": float(per[k]), "coef_max": float(d.max()),
                "detail": {"worst": name(k), "worst_index": k, "top": [[name(int(i)), float(per[i])] for i in top]}}
    if kind == "rotation6d":
        if bad:
            return {"rot_mean_deg": nan, "rot_p99_deg": nan, "rot_max_deg": nan, "detail": {}}
        a = rotation_angle_deg(ref, out)
        return {"rot_mean_deg": float(a.mean()), "rot_p99_deg": float(np.percentile(a, PERCENTILE)),
                "rot_max_deg": float(a.max()), "detail": {}}
    if kind == "points":
        if bad:
            return {"point_p99_px": nan, "point_mean_px": nan, "point_max_px": nan, "detail": {}}
        e = np.linalg.norm((out - ref).reshape(n, -1, ref.shape[-1])[..., :2], axis=-1)
        worst = int(np.argmax(e.max(0)))
        return {"point_p99_px": float(np.percentile(e, PERCENTILE)), "point_mean_px": float(e.mean()),
                "point_max_px": float(e.max()), "detail": {"worst_point": worst}}
    if bad:
        return {"value_p99": nan, "value_max": nan, "detail": {}}
    d = np.abs(out - ref)
    return {"value_p99": float(np.percentile(d, PERCENTILE)), "value_max": float(d.max()), "detail": {}}


def task_metrics(outputs_spec, ref: dict[str, np.ndarray], out: dict[str, np.ndarray]) -> dict:
    """{metric: value} over every output of the spec (the worse output per metric), plus
    ``"task"``: {metric: {"output": name, **detail}} naming the output (and coefficient) behind it."""
    res: dict = {}
    where: dict = {}
    for t in outputs_spec:
        if t.name not in ref or t.name not in out:
            continue
        m = metrics_of_output(getattr(t, "kind", ""), ref[t.name], out[t.name], getattr(t, "labels", ()))
        detail = m.pop("detail")
        for k, v in m.items():
            if k not in res or not (res[k] >= v):     # NaN wins: it must fail
                res[k] = v
                where[k] = {"output": t.name, **detail}
    res["task"] = where
    return res


def metrics_for(outputs_spec) -> set[str]:
    """The metric names this model's outputs produce (bounds on others do not apply to it)."""
    kinds = {getattr(t, "kind", "") for t in outputs_spec}
    plain = any(k not in ("coefficients", "rotation6d", "points") for k in kinds)
    return {m for m, (k, _) in METRICS.items() if (k and k in kinds) or (not k and plain)}


def describe(metric: str, value, task: dict | None = None) -> str:
    """``coef_p99 0.082 (eyeBlinkLeft)`` / ``rot_p99_deg 2.41°``: a metric in its units, naming its output."""
    unit = METRICS.get(metric, ("", ""))[1]
    v = "nan" if value is None or value != value else f"{value:.4g}"
    w = (task or {}).get(metric) or {}
    who = w.get("worst") or w.get("output")
    return f"{metric} {v}{unit}" + (f" ({who})" if who and metric.startswith(("coef", "point", "value")) else "")


def tensor_diffs(ref: dict[str, np.ndarray], out: dict[str, np.ndarray], coef: str) -> dict:
    """Max / mean abs diff over all outputs, per output, and the cosine of the
    coefficient vectors (per sample; mean and min). Pure."""
    per = {}
    for k, r in ref.items():
        if k not in out:
            raise KeyError(f"output {k!r} missing (got {sorted(out)})")
        d = np.abs(out[k].astype(np.float64) - r.astype(np.float64))
        per[k] = {"max_abs": float(np.max(d)) if d.size else 0.0, "mean_abs": float(np.mean(d)) if d.size else 0.0}
    all_max = max(v["max_abs"] for v in per.values())
    total = sum(ref[k].size for k in per)
    all_mean = sum(per[k]["mean_abs"] * ref[k].size for k in per) / max(1, total)
    a = ref[coef].reshape(len(ref[coef]), -1).astype(np.float64)
    b = out[coef].reshape(len(out[coef]), -1).astype(np.float64)
    cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return {"max_abs": all_max, "mean_abs": all_mean, "cosine": float(cos.mean()), "cosine_min": float(cos.min()),
            "per_output": per}


def _finite(d: dict) -> bool:
    return all(np.isfinite(v).all() for v in d.values())


def output_metrics(spec, sets: dict, ref: dict[str, dict[str, np.ndarray]],
                   out: dict[str, dict[str, np.ndarray]],
            outputs: list[str] | None = None) -> dict:
    """Metrics of one variant's outputs vs the reference outputs on the same sets. Pure.

    ``outputs``: the outputs that can be compared (an imported file may lack some, e.g. MediaPipe's
    blendshape model has no rotation); default all of the reference's.
    Keys: max_abs, mean_abs, cosine, cosine_min (over clean+noisy), per_output, the per-output task
    metrics of ``harness.gate.output_metrics.task_metrics`` (coef_p99, rot_p99_deg, point_p99_px, ...; "task"
    names the output / coefficient behind each),
    mne_lips/eyes/avg (clean), mne_*_noisy, ref_mne_avg(_noisy), dmne, dmne_noisy (pp)."""
    coef = spec.outputs[0].name
    if outputs is not None:
        ref = {s: {k: d[k] for k in outputs if k in d} for s, d in ref.items()}
        out = {s: {k: d[k] for k in outputs} for s, d in out.items()}
    cat = lambda d: {k: np.concatenate([d[s][k] for s in EVAL_SETS]) for k in d["clean"]}  # noqa: E731
    m = tensor_diffs(cat(ref), cat(out), coef)
    m.update(task_metrics(spec.outputs, cat(ref), cat(out)))
    for s in EVAL_SETS:
        suffix = "" if s == "clean" else "_noisy"
        if not _finite(out[s]):
            mne = {"lips": float("nan"), "eyes": float("nan"), "avg": float("nan")}
        else:
            mne = spec.score(out[s], sets[s])
        r = spec.score(ref[s], sets[s])
        for part in ("lips", "eyes", "avg"):        # a task without lips/eyes parts (the detector) reports avg only
            m[f"mne_{part}{suffix}"] = float(mne.get(part, float("nan")))
        m[f"ref_mne_avg{suffix}"] = float(r["avg"])
        m[f"dmne{suffix}"] = float(mne["avg"]) - float(r["avg"])
    return m
