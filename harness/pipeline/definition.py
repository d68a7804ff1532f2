"""Which definition adapter (``models.blendshapes.definition``) a pipeline's blendshape stage reads through.

``--definition-adapter auto`` (the default): when the landmark stage is another model's file (it runs through an
import adapter) and the blendshape stage is ours, the adapter fitted for that file: loaded from
``$BLENDBENCH_DEFINITION_DIR`` (default ``<repo>/.cache/definition``) by the file's sha256, else fitted on renders
through it once (about a minute) and kept there. ``none``: no adapter (the pipeline warns). A path: that adapter.
"""
from __future__ import annotations

import os
from pathlib import Path

from models.errors import BadInput
from models.paths import REPO_ROOT


def definition_dir() -> Path:
    return Path(os.environ.get("BLENDBENCH_DEFINITION_DIR") or REPO_ROOT / ".cache" / "definition")


def pipeline_definition(pipe, how: str, log=None, n: int | None = None):
    """The DefinitionAdapter for ``pipe`` by ``how`` (auto | none | a .npz path), or None; ``n``: renders to fit
    on (default ``FIT_N``)."""
    if how == "none" or (how == "auto" and not pipe.foreign_landmarks):
        return None                         # (models.blendshapes.definition imports torch: only when needed)
    from models.blendshapes.definition import FIT_N, DefinitionAdapter, fit_through
    if how != "auto":
        if not Path(how).is_file():
            raise BadInput(f"--definition-adapter {how}: no such file (auto, none or an adapter .npz)")
        return DefinitionAdapter.load(how)
    from models.landmarks.renderer import egl_available
    from quantization.manifest import sha256_file
    sha = sha256_file(Path(pipe.landmark_stage.ref))
    path = definition_dir() / f"{sha[:16]}.npz"
    if path.is_file():
        try:
            return DefinitionAdapter.load(path)
        except BadInput as e:               # a damaged cache entry: fitted again below
            if log:
                log(f"{e}; fitting it again")
    ok, why = egl_available()
    if not ok:                              # the renders it is fitted on need the renderer
        if log:
            log(f"definition adapter: cannot fit one here (EGL unavailable: {why}); running without it")
        return None
    stage = pipe.landmark_stage
    adapter = fit_through(lambda x: stage(x)[0], n or FIT_N, source=sha, log=log)
    adapter.save(path)
    if log:
        log(f"definition adapter for {Path(stage.ref).name} kept in {path}")
    return adapter
