"""How many of a model's first convolutions each int8 scheme keeps in float (``float_layers.toml``)."""
from __future__ import annotations

import tomllib
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

from models.errors import BadInput

CONFIG = Path(__file__).with_name("float_layers.toml")
# (model, precision) -> N set for this process only by :func:`overridden` (a search that needs the fully
# quantized file as its starting point, whatever the shipped table says)
_OVERRIDES: dict[tuple[str, str], int] = {}


@lru_cache(maxsize=1)
def _table() -> dict:
    return tomllib.loads(CONFIG.read_text())


def float_first(model: str, precision: str) -> int:
    """N: the first N convolutions (execution order) of ``model`` stay float under ``precision``."""
    if (model, precision) in _OVERRIDES:
        return _OVERRIDES[(model, precision)]
    value = _table().get(model, {}).get(precision, 0)
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadInput(f"{CONFIG}: [{model}] {precision} = {value!r}: the exporters take a count of first "
                       f"convolutions (an integer); a list of layer names is not read here")
    return value


@contextmanager
def overridden(model: str, precision: str, n: int):
    """``float_first(model, precision)`` answers ``n`` inside the block (this process only)."""
    key = (model, precision)
    had, old = key in _OVERRIDES, _OVERRIDES.get(key)
    _OVERRIDES[key] = int(n)
    try:
        yield
    finally:
        if had:
            _OVERRIDES[key] = old
        else:
            _OVERRIDES.pop(key, None)


def write_recipe(path: str | Path, model: str, precision: str, value: int | list[str], why: list[str]) -> Path:
    """Set ``[model] precision = value`` in the TOML file ``path`` (created if missing), ``why`` as the comment
    lines above it. The comment block directly above an existing key is the old value's reason and is replaced;
    every other line of the file is kept. The result must parse (and say ``value``), else nothing is written."""
    import json
    path = Path(path)
    text = path.read_text() if path.is_file() else ""
    lines = text.splitlines()
    rendered = str(value) if isinstance(value, int) else "[" + ", ".join(json.dumps(v) for v in value) + "]"
    block = [f"# {w}" for w in why] + [f"{precision} = {rendered}"]
    head = next((i for i, ln in enumerate(lines) if ln.strip() == f"[{model}]"), None)
    if head is None:
        lines += ([""] if lines else []) + [f"[{model}]"] + block
    else:
        end = next((i for i in range(head + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
        key = next((i for i in range(head + 1, end) if lines[i].split("=")[0].strip() == precision), None)
        if key is None:
            lines[end:end] = block
        else:
            start = key
            while start - 1 > head and lines[start - 1].lstrip().startswith("#"):
                start -= 1
            lines[start:key + 1] = block
    out = "\n".join(lines) + "\n"
    try:
        parsed = tomllib.loads(out)
    except tomllib.TOMLDecodeError as e:
        raise BadInput(f"{path}: not valid TOML before or after the recipe was set ({e})") from None
    if parsed.get(model, {}).get(precision) != value:
        raise BadInput(f"{path}: [{model}] {precision} did not read back as written")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(out)
    return path
