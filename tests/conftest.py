"""Registers the tests' tiny models (``tests/tiny_models.py``) for this process and every subprocess it starts
(workers, CLI runs), through the registry's plugin variable, and gives them a release store of their own."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from models.registry import PLUGINS_ENV

_PLUGIN = str(Path(__file__).resolve().parent / "tiny_models.py")
os.environ[PLUGINS_ENV] = ",".join(filter(None, [os.environ.get(PLUGINS_ENV), _PLUGIN]))
# a release store of the tests' own: a release tagged on this machine (.cache/releases) must not turn a test
# nightly's release A/B step on
if "BLENDBENCH_RELEASES" not in os.environ:
    import tempfile
    os.environ["BLENDBENCH_RELEASES"] = tempfile.mkdtemp(prefix="bb-test-releases-")


@pytest.fixture(scope="session")
def pg_server(tmp_path_factory):
    """URL of a database on a real PostgreSQL server (tests/pg_server.py)."""
    from pg_server import server_url, unavailable
    try:
        import psycopg  # noqa: F401
    except ImportError:
        unavailable("the psycopg package is not installed")
    url, stop = server_url(tmp_path_factory)
    yield url
    stop()


@pytest.fixture
def pg_url(pg_server):
    """A fresh, empty PostgreSQL database for one test."""
    from pg_server import fresh_database
    return fresh_database(pg_server)


@pytest.fixture(autouse=True)
def _fresh_eval_cache():
    """Each test starts with no held-out sets or outputs remembered from another (harness.gate.eval_cache)."""
    from harness.gate import eval_cache
    eval_cache.clear()
    yield
    eval_cache.clear()
