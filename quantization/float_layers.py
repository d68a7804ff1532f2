"""How many of a model's first convolutions each int8 scheme keeps in float (``float_layers.toml``)."""
from __future__ import annotations

import tomllib
from functools import lru_cache
from pathlib import Path

CONFIG = Path(__file__).with_name("float_layers.toml")


@lru_cache(maxsize=1)
def _table() -> dict:
    return tomllib.loads(CONFIG.read_text())


def float_first(model: str, precision: str) -> int:
    """N: the first N convolutions (execution order) of ``model`` stay float under ``precision``."""
    return int(_table().get(model, {}).get(precision, 0))
