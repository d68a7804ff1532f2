"""Reading the harness's TOML files (thresholds, known engine limits, device profiles) with one-line errors."""
from __future__ import annotations

import tomllib
from pathlib import Path

from models.errors import BadInput


def read_toml(path: str | Path, what: str) -> dict:
    """The parsed file; BadInput "<path>: <what> not found" / "not valid TOML (...)" / "cannot read <what> (...)"."""
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BadInput(f"{path}: {what} not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise BadInput(f"{path}: not valid TOML ({e})") from None
    except OSError as e:
        raise BadInput(f"{path}: cannot read {what} ({e.strerror or type(e).__name__})") from None
