"""Run history in one SQLite file (default ``reports/history.sqlite``, WAL journal).

Tables: ``runs`` (one per stored report), ``rows`` (one per bench row, the full row
as JSON beside the queryable columns) and ``repeats`` (per-repeat medians of each
row, what the noise-aware regression check needs). A run is stored in ONE
transaction, so a process killed while storing leaves either the whole run or
nothing. ``nightly_lock`` keeps two nightlies from interleaving: the second waits
briefly, then refuses with a message naming the holder.
"""
from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import sqlite3
import time
from pathlib import Path

from models.errors import BadInput

DEFAULT_DB = Path("reports/history.sqlite")
SCHEMA_VERSION = 1
ROW_FIELDS = ["model", "variant", "format", "precision", "backend", "threads", "status", "reason", "p50_ms",
              "p90_ms", "p99_ms", "mean_ms", "std_ms", "min_ms", "n_runs", "peak_rss_mb", "mne_avg",
              "mne_avg_noisy", "dmne", "dmne_noisy", "gflops"]
_REAL = {"p50_ms", "p90_ms", "p99_ms", "mean_ms", "std_ms", "min_ms", "peak_rss_mb", "mne_avg", "mne_avg_noisy",
         "dmne", "dmne_noisy", "gflops"}
SCHEMA = f"""
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY, created TEXT NOT NULL, stored TEXT NOT NULL, git_sha TEXT, mode TEXT,
    device TEXT, status TEXT NOT NULL, n_rows INTEGER NOT NULL, n_ok INTEGER NOT NULL, n_failed INTEGER NOT NULL,
    n_skipped INTEGER NOT NULL, regressions INTEGER, summary TEXT, comparison TEXT, machine TEXT,
    versions TEXT, report_path TEXT);
CREATE TABLE IF NOT EXISTS rows (
    id INTEGER PRIMARY KEY, run_id TEXT NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
    {", ".join(f + (" REAL" if f in _REAL else " INTEGER" if f in ("threads", "n_runs") else " TEXT")
               for f in ROW_FIELDS)}, data TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS repeats (
    row_id INTEGER NOT NULL REFERENCES rows(id) ON DELETE CASCADE, idx INTEGER NOT NULL, p50_ms REAL NOT NULL,
    PRIMARY KEY (row_id, idx));
CREATE INDEX IF NOT EXISTS rows_by_run ON rows(run_id);
CREATE INDEX IF NOT EXISTS rows_by_key ON rows(model, variant, backend, threads);
"""


class HistoryLocked(BadInput):
    """Another process holds the nightly lock."""


@contextlib.contextmanager
def nightly_lock(db_path: str | Path, wait_s: float = 10.0, poll_s: float = 0.2):
    """Exclusive lock on ``<db>.lock`` for a whole nightly; released when the process ends, however it ends."""
    lock_path = Path(str(db_path) + ".lock")
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown process"
                    raise HistoryLocked(f"{lock_path}: another nightly holds the history lock ({holder}); "
                                        f"waited {wait_s:g} s, refusing to interleave") from None
                time.sleep(poll_s)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} since {dt.datetime.now().isoformat(timespec='seconds')}".encode(), 0)
        yield lock_path
    finally:
        os.close(fd)


class History:
    def __init__(self, path: str | Path = DEFAULT_DB, create: bool = True):
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise BadInput(f"{self.path}: no history database (run `blendbench nightly` first)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            self.db.row_factory = sqlite3.Row
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            self.db.execute("PRAGMA foreign_keys=ON")
            version = self.db.execute("PRAGMA user_version").fetchone()[0]
            if version not in (0, SCHEMA_VERSION):
                raise BadInput(f"{self.path}: history schema {version}, this blendbench reads {SCHEMA_VERSION}")
            if version == 0:
                self.db.executescript("BEGIN IMMEDIATE;" + SCHEMA + f"PRAGMA user_version={SCHEMA_VERSION};COMMIT;")
        except sqlite3.DatabaseError as e:
            raise BadInput(f"{self.path}: not a usable SQLite history database ({e})") from None

    def close(self) -> None:
        self.db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ writing
    def store_run(self, report: dict, report_path: str | Path | None = None) -> None:
        """Store a report's run and every row in one transaction (all or nothing)."""
        rows = report["rows"]
        statuses = [r.get("status") for r in rows]
        failed_steps = [s["name"] for s in report.get("steps", []) if s.get("status") == "failed"]
        cur = self.db.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            if cur.execute("SELECT 1 FROM runs WHERE run_id=?", (report["run_id"],)).fetchone():
                raise BadInput(f"{self.path}: run {report['run_id']} is already stored")
            cur.execute(
                "INSERT INTO runs (run_id, created, stored, git_sha, mode, device, status, n_rows, n_ok, n_failed,"
                " n_skipped, machine, versions, report_path) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (report["run_id"], report.get("created") or _now(), _now(), report.get("git_sha"),
                 report.get("mode"), report.get("device"),
                 "failed: " + ", ".join(failed_steps) if failed_steps else "ok", len(statuses),
                 statuses.count("ok"), statuses.count("failed"), statuses.count("skipped"),
                 json.dumps(report.get("machine")), json.dumps(report.get("versions")),
                 str(report_path) if report_path else None))
            for r in rows:
                vals = [r.get(f) for f in ROW_FIELDS]
                cur.execute(f"INSERT INTO rows ({', '.join(ROW_FIELDS)}, run_id, data) VALUES "
                            f"({', '.join('?' * len(ROW_FIELDS))}, ?, ?)",
                            vals + [report["run_id"], json.dumps(r, default=str)])
                row_id = cur.lastrowid
                cur.executemany("INSERT INTO repeats (row_id, idx, p50_ms) VALUES (?,?,?)",
                                [(row_id, i, float(x)) for i, x in enumerate(r.get("repeat_p50_ms") or [])
                                 if x is not None])
            cur.execute("COMMIT")
        except BaseException:
            cur.execute("ROLLBACK")
            raise

    def set_comparison(self, run_id: str, comparison: dict) -> None:
        with self.db:
            self.db.execute("UPDATE runs SET regressions=?, summary=?, comparison=? WHERE run_id=?",
                            (comparison["regressions"], comparison["summary"],
                             json.dumps(comparison, default=str), run_id))

    # ------------------------------------------------------------ reading
    def runs(self, mode: str | None = None, limit: int | None = None, exclude: str | None = None) -> list[dict]:
        """Stored runs, newest first."""
        q, args = "SELECT * FROM runs WHERE 1=1", []
        if mode is not None:
            q += " AND mode=?"
            args.append(mode)
        if exclude is not None:
            q += " AND run_id<>?"
            args.append(exclude)
        q += " ORDER BY created DESC, rowid DESC"
        if limit is not None:
            q += " LIMIT ?"
            args.append(int(limit))
        return [dict(r) for r in self.db.execute(q, args)]

    def run_rows(self, run_id: str) -> list[dict]:
        """The stored rows of a run, each with its ``repeat_p50_ms`` from the repeats table."""
        out = []
        for rec in self.db.execute("SELECT id, data FROM rows WHERE run_id=? ORDER BY id", (run_id,)):
            r = json.loads(rec["data"])
            r["repeat_p50_ms"] = [x[0] for x in self.db.execute(
                "SELECT p50_ms FROM repeats WHERE row_id=? ORDER BY idx", (rec["id"],))]
            out.append(r)
        return out

    def recent(self, k: int, mode: str | None = None, exclude: str | None = None) -> list[dict]:
        """The last k runs (newest first) as ``{"run_id", "created", "rows"}``."""
        return [{"run_id": r["run_id"], "created": r["created"], "rows": self.run_rows(r["run_id"])}
                for r in self.runs(mode=mode, limit=k, exclude=exclude)]

    def series(self, mode: str | None = None, limit: int | None = None) -> dict[tuple, list[tuple[str, float]]]:
        """(model, variant, backend, threads) -> [(run_id, p50_ms)] oldest first, ok rows only."""
        ids = [r["run_id"] for r in self.runs(mode=mode, limit=limit)][::-1]
        out: dict[tuple, list[tuple[str, float]]] = {}
        for run_id in ids:
            for rec in self.db.execute("SELECT model, variant, backend, threads, p50_ms FROM rows WHERE run_id=? "
                                       "AND status='ok' AND p50_ms IS NOT NULL", (run_id,)):
                out.setdefault((rec[0], rec[1], rec[2], rec[3]), []).append((run_id, rec[4]))
        return out

    def integrity(self) -> str:
        return self.db.execute("PRAGMA integrity_check").fetchone()[0]


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
