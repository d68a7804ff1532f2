"""Coverage, a gate figure: of the rows a run planned, how many were measured, and why the others were not.

A run is not clean because nothing failed: "measured N of M planned rows" comes first in its summary and report,
and every row not measured is listed with its reason (a backend not installed here, an engine limit, a crash).
"""
from __future__ import annotations

MEASURED = ("ok",)          # a row measured and within its bounds; a row failed on its bounds is measured too


def coverage(rows: list[dict]) -> dict:
    """How much of the plan was measured: ``{"planned", "measured", "failed", "known_limits", "missing":
    [{"variant", "backend", "threads", "status", "why"}]}``. Measured: ok, or failed on its accuracy bounds
    (the numbers were taken); every other row is listed with why it was not measured."""
    measured = [r for r in rows if r["status"] in MEASURED or r.get("failures")]
    missing = [{"variant": r.get("variant"), "backend": r.get("backend"), "threads": r.get("threads"), "status": r["status"],
                "why": (r.get("reason") or "").splitlines()[0][:200] if r.get("reason") else ""}
               for r in rows if not (r["status"] in MEASURED or r.get("failures"))]
    return {"planned": len(rows), "measured": len(measured),
            "failed": sum(r["status"] == "failed" for r in rows),
            "known_limits": sum(r["status"] == "unsupported" for r in rows), "missing": missing}


def coverage_text(cov: dict | None) -> str:
    """``measured 120 of 162 planned rows`` (the first words of a run's summary and report)."""
    if not cov:
        return "measured 0 of 0 planned rows"
    return f"measured {cov['measured']} of {cov['planned']} planned rows"
