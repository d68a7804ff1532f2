"""Shared fixtures of the reliability suite: the tiny model's artifacts, exported once."""
from __future__ import annotations

import pytest

MODEL = "blendshapes-tiny"


@pytest.fixture(scope="session")
def tiny_artifacts(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("tiny-art")
    export_all(out, [MODEL], calib_n=16, variants="onnx.fp32,tflite.fp32", progress=False)
    return out


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def pytest_collection_modifyitems(config, items):
    """``slow`` tests (the 30-kill run) only when asked for: ``-m slow`` or BLENDBENCH_RUN_SLOW=1."""
    import os
    if "slow" in (config.getoption("-m") or "") or os.environ.get("BLENDBENCH_RUN_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow or BLENDBENCH_RUN_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
