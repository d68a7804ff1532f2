"""The GPU delegate rules of ``gpu_rules.toml``: which models must run entirely on the GPU.

``{model: {"fully_delegated": bool, "imports": bool}}``; :func:`required_by` names the rule that makes a row's
partial delegation a failure (``harness.gate.row_checks.gpu_proof``), None when no rule does.
"""
from __future__ import annotations

from pathlib import Path

from models.errors import BadInput

DEFAULT_GPU_RULES = Path(__file__).with_name("gpu_rules.toml")
_KEYS = {"fully_delegated", "imports"}


def load_gpu_rules(path: str | Path | None = None) -> dict[str, dict[str, bool]]:
    """The rules per model; BadInput (one line) on an unknown model or key or a value that is not a boolean."""
    from models.registry import list_models
    from harness.toml_files import read_toml
    path = Path(path) if path is not None else DEFAULT_GPU_RULES
    data = read_toml(path, "GPU delegate rules")
    known = set(list_models())
    out = {}
    for model, table in data.items():
        if model not in known or not isinstance(table, dict):
            raise BadInput(f"{path}: [{model}] is not a table of a registered model "
                           f"(known: {', '.join(sorted(known))})")
        for k, v in table.items():
            if k not in _KEYS:
                raise BadInput(f"{path}: [{model}] unknown key {k!r} (known: {', '.join(sorted(_KEYS))})")
            if not isinstance(v, bool):
                raise BadInput(f"{path}: [{model}] {k} must be true or false, got {str(v)[:40]!r}")
        out[model] = {"fully_delegated": table.get("fully_delegated", False), "imports": table.get("imports", False)}
    return out


def required_by(row: dict, rules: dict[str, dict[str, bool]], path: str | Path | None = None) -> str | None:
    """``"gpu_rules.toml [landmarks] fully_delegated"`` when a rule requires this row's file to be fully
    delegated (an imported file only when the rule says ``imports = true``), else None."""
    rule = rules.get(row.get("model") or "")
    if not rule or not rule["fully_delegated"]:
        return None
    if (row.get("release") or "ours") != "ours" and not rule["imports"]:
        return None
    return f"{Path(path or DEFAULT_GPU_RULES).name} [{row['model']}] fully_delegated"
