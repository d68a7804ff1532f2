"""Numbers as the report tables show them: one formatting for every section (report, baselines, video,
op profiles, compare, validation)."""
from __future__ import annotations

import math


def cell(v, nd: int = 3) -> str:
    """A table cell: "–" for None, yes/no for a bool, a float with ``nd`` decimals (3 significant digits
    from 1e5 up), anything else as ``str``."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}" if abs(v) < 1e5 else f"{v:.3g}"
    return str(v)


def cell_spec(v, spec: str = ".3g", none: str = "–") -> str:
    """A table cell by format spec: ``none`` for None, "nan" for a non-finite float, else ``format(v, spec)``."""
    if v is None:
        return none
    if isinstance(v, float) and not math.isfinite(v):
        return "nan"
    return format(v, spec)
