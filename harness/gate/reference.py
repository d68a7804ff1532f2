"""What a variant is compared with: the checkpoint it was exported from, found by its sha256.

``blendbench export`` records ``source_checkpoint_sha256`` and ``source_checkpoint`` (the path) per
variant. :func:`resolve` finds a file with that sha256 among: the file given on the command line
(``--checkpoint``), the recorded path, the model's shipped weights. None of them matching is a
BadInput naming what was looked for, never a silent fallback to the shipped weights (a variant
exported from ``mine.pt`` measured against the shipped weights reports the wrong ΔMNE).
A variant exported without a checkpoint (a spec with no weights: the tests' seeded models) has
the spec's own build as its reference.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from models.errors import BadInput


@dataclass(frozen=True)
class Reference:
    model: str
    sha256: str | None          # of the checkpoint; None: the spec's seeded build, no checkpoint
    path: Path | None

    def label(self) -> str:
        """What a row says its reference is."""
        if self.sha256 is None:
            return f"torch {self.model} (spec's own build, no checkpoint)"
        return f"torch {self.model} from {self.path.name} (sha256 {self.sha256[:12]})"


def _sha(path: Path) -> str | None:
    from quantization.manifest import sha256_file
    try:
        return sha256_file(path) if path.is_file() else None
    except OSError:
        return None


def resolve(spec, sha256: str | None, recorded: str | None = None, given: str | Path | None = None,
            variant: str = "") -> Reference:
    """The reference checkpoint of a variant (module docstring); BadInput when none has its sha256."""
    if sha256 is None:
        return Reference(spec.name, None, None)
    seen = []
    for label, p in (("--checkpoint", given), ("recorded in the manifest", recorded),
                     ("shipped weights", spec.weights)):
        if p is None:
            continue
        p = Path(p)
        got = _sha(p)
        if got == sha256:
            return Reference(spec.name, sha256, p)
        seen.append(f"{label} {p} " + ("is missing" if got is None else f"has sha256 {got[:12]}"))
    raise BadInput(f"manifest.json: {variant or spec.name} was exported from a checkpoint with sha256 "
                   f"{sha256[:12]}, and no file has it ({'; '.join(seen) or 'nothing to look at'}); pass "
                   f"--checkpoint FILE with the checkpoint it was exported from, or re-export")
