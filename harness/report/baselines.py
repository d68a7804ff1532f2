"""The report's tables of baseline releases (MediaPipe's models): ratios ours / baseline and what their MNE means.

Rendered from report.json alone (``baseline_ratios``, ``pipeline_ratios``,
``baselines`` written by the nightly; harness.imports.ratios computes them).
"""
from __future__ import annotations

from harness.cells import cell

MNE_NOTES = {
    "blendshapes": (
        "MediaPipe's blendshape model gives GHUM blendshape coefficients; the harness rebuilds the 146 points "
        "with ICT-FaceKit's shapes of the same names on each sample's true identity and pose. Its MNE on ICT "
        "data therefore measures how far GHUM's shape semantics are from ICT's (it can be worse than predicting "
        "all-neutral), not how accurate the model is: compare its latency, not its MNE. It has no rotation "
        "output, so its rows compare the 52 blendshapes only."),
    "landmarks": (
        "MediaPipe's landmark model is scored against our registration of MediaPipe's 478-point topology on "
        "the ICT head (models/face/registration.py) on rendered tracked crops: its MNE includes the "
        "registration's residual and the gap between renders and the real photos it was trained on. Its face "
        "flag outputs are not part of the task and are ignored."),
}


def _ci(r: dict) -> str:
    if r.get("ratio_lo") is None:
        return "– (1 repeat)"
    return f"{r['ratio_lo']:.3f}–{r['ratio_hi']:.3f}"


def baseline_tables(rep: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """(title, header, rows, note) tables for the report; none when the run has no baseline rows."""
    out = []
    info = rep.get("baselines")
    ratios = rep.get("baseline_ratios") or []
    pipes = rep.get("pipeline_ratios") or []
    if info:
        rows = [["imported", ", ".join(info.get("imported") or []) or "none"]]
        if info.get("reason"):
            rows.append(["skipped", info["reason"]])
        if info.get("licence"):
            rows.append(["licence", info["licence"]])
        if info.get("imported"):
            rows += [[f"{task} MNE", note] for task, note in MNE_NOTES.items()
                     if any(task in n for n in info["imported"])]
        out.append(("Baselines: MediaPipe's released models", ["", ""], rows,
                    "same backends, held-out sets and budget as ours; reference of their validation: the same "
                    "file on LiteRT (there is no float original to compare with)"))
    if ratios:
        cols = ["model", "variant", "baseline", "backend", "threads", "ours p50", "baseline p50", "ratio p50",
                "95% CI", "ratio p90"]
        out.append(("Latency ratio ours / MediaPipe (same run)", cols,
                    [[r["model"], r["variant"], r["baseline"], r["backend"], str(r["threads"]),
                      cell(r["ours_p50_ms"]), cell(r["baseline_p50_ms"]), cell(r["ratio_p50"]), _ci(r),
                      cell(r.get("ratio_p90"))] for r in ratios],
                    "ratio < 1: ours is faster; p50 ratio = geometric mean of the per-repeat ratios (repeat i of "
                    "both rows ran in the same interleaved pass), Student-t interval over repeats"))
    if pipes:
        cols = ["pipeline", "variant", "baseline", "backend", "threads", "ours p90", "baseline p90", "ratio p90"]
        out.append(("Full pipeline ours / MediaPipe (frame budget p90)", cols,
                    [[r["pipeline"], r["variant"], r["baseline"], r["backend"], str(r["threads"]),
                      cell(r["ours_p90_ms"], 2), cell(r["baseline_p90_ms"], 2), cell(r["ratio_p90"])] for r in pipes],
                    "p90 of the frame = stage p90s + the same measured pre/post-processing for both"))
    return out
