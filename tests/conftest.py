"""Registers the tests' tiny models (``tests/tiny_models.py``) for this process and every subprocess it starts
(workers, CLI runs), through the registry's plugin variable."""
from __future__ import annotations

import os
from pathlib import Path

from models.registry import PLUGINS_ENV

_PLUGIN = str(Path(__file__).resolve().parent / "tiny_models.py")
os.environ[PLUGINS_ENV] = ",".join(filter(None, [os.environ.get(PLUGINS_ENV), _PLUGIN]))
