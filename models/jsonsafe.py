"""Values as strict JSON: numpy scalars and arrays as Python numbers and lists, NaN / Inf as null.
Standard library only at import (the worker in a side venv uses it)."""
from __future__ import annotations

import math
from pathlib import PurePath


def json_clean(obj):
    """NaN / Inf -> None (strict JSON), recursively through dicts, lists and tuples."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    return obj


def json_default(o):
    """``json.dumps(..., default=json_default)``: numpy scalars and arrays (``.tolist()``), other objects
    with an ``.item()``, and paths (``str``); anything else is a TypeError."""
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    if isinstance(o, PurePath):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def json_default_str(o):
    """As :func:`json_default`, but anything else is written as its ``str()``: for a result that must be
    written whatever an engine put in it (the worker's)."""
    try:
        return json_default(o)
    except TypeError:
        return str(o)
