"""A real PostgreSQL server for the tests: ``$BLENDBENCH_TEST_PG`` (what ``.ci/run`` starts), else a
throwaway cluster started here with ``scripts/pg_test_server.sh`` when the server binaries exist.
Without either, a test that needs it skips and says why; under ``CI=true`` it fails instead."""
from __future__ import annotations

import os
import subprocess
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "pg_test_server.sh"


def unavailable(why: str):
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"PostgreSQL tests cannot run under CI: {why}", pytrace=False)
    pytest.skip(f"no PostgreSQL server: {why} (set BLENDBENCH_TEST_PG=postgresql://... or install postgresql)")


def server_url(tmp_factory) -> tuple[str, callable]:
    """(URL of a server database, stop function)."""
    url = os.environ.get("BLENDBENCH_TEST_PG")
    if url:
        return url, lambda: None
    d = tmp_factory.mktemp("pg")
    os.chmod(d, 0o755)
    for parent in d.parents:      # the postgres user walks down to its data folder
        if parent == Path("/tmp") or parent == Path("/"):
            break
        os.chmod(parent, os.stat(parent).st_mode | 0o055)
    port = str(54400 + uuid.uuid4().int % 500)
    p = subprocess.run(["bash", str(SCRIPT), "start", str(d), port], capture_output=True, text=True, timeout=120)
    if p.returncode != 0:
        unavailable(f"{SCRIPT.name} start failed: {(p.stderr or p.stdout).strip().splitlines()[-1:]}")
    return p.stdout.strip().splitlines()[-1], lambda: subprocess.run(["bash", str(SCRIPT), "stop", str(d)],
                                                                        capture_output=True, timeout=120)


def fresh_database(server: str) -> str:
    """A new empty database on ``server`` (the URL of any database there); its URL."""
    import psycopg
    name = "bb_" + uuid.uuid4().hex[:12]
    with psycopg.connect(server, autocommit=True, connect_timeout=10) as c:
        c.execute(f"CREATE DATABASE {name}")
    return server.rsplit("/", 1)[0] + "/" + name
