"""The history store on a real PostgreSQL server and the schema migrations on both dialects."""
from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from harness.history.store import History, HistoryLocked, nightly_lock
from harness.history.migrations import LATEST, MIGRATIONS
from test_history import CRASH, make_run

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'h.sqlite'}"
    return request.getfixturevalue("pg_url")


def _on(device: str, run: dict) -> dict:
    run["device"] = device
    return run


def test_store_read_back_and_per_device_reads(db_url):
    with History(db_url) as h:
        h.store_run(_on("lab-x86-a", make_run("r01")))
        h.store_run(_on("lab-x86-b", make_run("r02", seed=1)))
        cluster = make_run("r03", seed=2)                 # one run measuring two devices
        for i, r in enumerate(cluster["rows"]):
            r["device"] = "lab-x86-a" if i % 2 else "lab-x86-b"
        h.store_run(cluster)
        assert h.schema_version() == LATEST and h.integrity() == "ok"
        assert [r["run_id"] for r in h.runs()] == ["r03", "r02", "r01"]
        assert h.runs()[0]["devices"] == ["lab-x86-a", "lab-x86-b"]
        assert [r["run_id"] for r in h.runs(device="lab-x86-a")] == ["r03", "r01"]
        rows = h.run_rows("r01")
        assert len(rows) == 4 and rows[0]["repeat_p50_ms"] == pytest.approx(make_run("r01")["rows"][0]["repeat_p50_ms"])
        assert {r["device"] for r in h.run_rows("r03", device="lab-x86-b")} == {"lab-x86-b"}
        base = h.recent(5, mode="full", exclude="r03", device="lab-x86-b")
        assert [b["run_id"] for b in base] == ["r02"] and all(r["device"] == "lab-x86-b" for r in base[0]["rows"])
        assert h.devices() == ["lab-x86-a", "lab-x86-b"]
        assert {k[4] for k in h.series()} == {"lab-x86-a", "lab-x86-b"}
        with pytest.raises(Exception, match="already stored"):
            h.store_run(make_run("r01"))
        assert len(h.run_rows("r01")) == 4


def test_killed_store_leaves_nothing_on_postgres(pg_url):
    with History(pg_url) as h:
        h.store_run(make_run("r01"))
    code = CRASH.format(repo=str(REPO), tests=str(REPO / "tests"), db=pg_url)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == -9, p.stderr
    with History(pg_url) as h:
        assert h.integrity() == "ok" and [r["run_id"] for r in h.runs()] == ["r01"]
        assert h.db.one("SELECT count(*) AS n FROM rows")["n"] == 4
        assert h.db.one("SELECT count(*) AS n FROM repeats")["n"] == 20
        h.store_run(make_run("r99"))
        assert len(h.run_rows("r99")) == 4


def test_a_v1_sqlite_history_is_migrated_in_place(tmp_path):
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    con.executescript(MIGRATIONS[0][2]["sqlite"] + ";PRAGMA user_version=1;")
    con.execute("INSERT INTO runs (run_id, created, stored, mode, device, status, n_rows, n_ok, n_failed, n_skipped)"
                " VALUES ('old1', '2025', '2025', 'full', 'mobile-60fps', 'ok', 1, 1, 0, 0)")
    con.execute("INSERT INTO rows (run_id, model, variant, backend, threads, status, p50_ms, data) VALUES "
                "('old1', 'm', 'm.onnx.fp32', 'onnxruntime', 1, 'ok', 1.5, '{\"model\": \"m\"}')")
    con.commit()
    con.close()
    with History(db) as h:
        assert h.schema_version() == LATEST
        assert h.run_rows("old1")[0]["device"] == "mobile-60fps"
        assert [r["version"] for r in h.db.all("SELECT version FROM schema_migrations ORDER BY version")] == \
            [v for v, _, _ in MIGRATIONS]
        assert h.integrity() == "ok"
    with sqlite3.connect(db) as con:
        assert con.execute("PRAGMA user_version").fetchone()[0] == LATEST


def test_a_newer_schema_is_refused(db_url):
    with History(db_url) as h:
        h.db.execute("INSERT INTO schema_migrations (version, name, applied) VALUES (?, 'future', 'x')",
                     (LATEST + 1,))
    with pytest.raises(Exception, match=rf"history schema {LATEST + 1}, this blendbench reads up to {LATEST}"):
        History(db_url)


MIGRATE = """
import sys
sys.path.insert(0, {repo!r})
from harness.history.store import History
with History({db!r}) as h:
    print(h.schema_version())
"""


def test_concurrent_first_connections_migrate_once(pg_url):
    procs = [subprocess.Popen([sys.executable, "-c", MIGRATE.format(repo=str(REPO), db=pg_url)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    assert {o[0].strip() for o in outs} == {str(LATEST)}
    with History(pg_url) as h:
        assert h.db.one("SELECT count(*) AS n FROM schema_migrations")["n"] == len(MIGRATIONS)


HOLDER = """
import sys, time
sys.path.insert(0, {repo!r})
from harness.history.store import nightly_lock
with nightly_lock({db!r}, devices=["lab-x86-a"], reports={reports!r}):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_per_device_advisory_locks(pg_url, tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLDER.format(repo=str(REPO), db=pg_url,
                                                                   reports=str(tmp_path / "a"))],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(HistoryLocked, match=rf"device 'lab-x86-a' \(blendbench nightly lock pid {holder.pid}"):
            with nightly_lock(pg_url, wait_s=0.5, devices=["lab-x86-b", "lab-x86-a"], reports=tmp_path / "b"):
                pass
        with nightly_lock(pg_url, wait_s=0.5, devices=["lab-x86-b"], reports=tmp_path / "b"):
            pass                                          # another device runs at once
        with pytest.raises(HistoryLocked, match="report folder"):   # the same local folders: refused
            with nightly_lock(pg_url, wait_s=0.3, devices=["lab-x86-b"], reports=tmp_path / "a"):
                pass
    finally:
        holder.kill()
        holder.wait()
    with nightly_lock(pg_url, wait_s=5, devices=["lab-x86-a"], reports=tmp_path / "a"):
        pass                                              # freed when the holder's connection died


def test_bad_postgres_url_is_one_line(tmp_path, capsys):
    from harness.cli import main
    assert main(["history", "--db", "postgresql://nobody@127.0.0.1:1/none"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --db postgresql://nobody@127.0.0.1:1/none: cannot connect")
    assert main(["history", "--db", "mysql://x/y"]) == 2
    assert "unknown database URL scheme" in capsys.readouterr().err


def test_without_a_server_a_test_skips_outside_ci_and_fails_under_ci(monkeypatch):
    from pg_server import unavailable
    monkeypatch.setenv("CI", "")
    with pytest.raises(pytest.skip.Exception, match="no PostgreSQL server: gone"):
        unavailable("gone")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="PostgreSQL tests cannot run under CI: gone"):
        unavailable("gone")
