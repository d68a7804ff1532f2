"""Run history: one store for SQLite (one machine) and PostgreSQL (a team), chosen by URL.

``--db reports/history.sqlite`` / ``sqlite:///reports/history.sqlite`` (the default, WAL
journal) or ``--db postgresql://user@host/db``. Tables (``harness/history/migrations.py``,
versioned): ``runs`` (one per stored report), ``rows`` (one per bench row, the full row
as JSON beside the queryable columns, and the ``device`` it was measured on) and
``repeats`` (per-repeat medians of each row, what the noise-aware regression check
needs). A run is stored in ONE transaction, so a process killed while storing leaves
either the whole run or nothing, and concurrent writers never interleave a run's rows.

Reading is per device: ``runs``/``recent``/``series`` take ``device=``, so the
regression check compares a device only with that device's earlier rows.

:func:`nightly_lock` keeps two nightlies from measuring the same thing at once: with
SQLite a file lock beside the database (one machine, one writer); with PostgreSQL a
file lock on the local report folder plus one advisory lock per device, so nightlies of
different devices from many hosts run at once and two of the same device do not. A
second nightly waits briefly, then refuses with a message naming the holder.
"""
from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import hashlib
import json
import os
import time
from pathlib import Path

from models.errors import BadInput

from harness.history.database import Database, is_postgres, sqlite_path
from harness.history.migrations import LATEST as SCHEMA_VERSION, ROW_FIELDS, migrate

DEFAULT_DB = Path("reports/history.sqlite")
DEFAULT_DEVICE = "this-machine"
__all__ = ["DEFAULT_DB", "History", "HistoryLocked", "nightly_lock", "SCHEMA_VERSION", "row_device"]


class HistoryLocked(BadInput):
    """Another process holds the nightly lock."""


@contextlib.contextmanager
def _file_lock(lock_path: Path, wait_s: float, poll_s: float, what: str):
    """Exclusive flock on ``lock_path``; released when the process ends, however it ends."""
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
                    raise HistoryLocked(f"{lock_path}: another nightly holds the {what} lock ({holder}); "
                                        f"waited {wait_s:g} s, refusing to interleave") from None
                time.sleep(poll_s)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} since {dt.datetime.now().isoformat(timespec='seconds')}".encode(), 0)
        yield lock_path
    finally:
        os.close(fd)


def device_lock_key(device: str) -> int:
    """The PostgreSQL advisory-lock key of a device (signed 64 bit)."""
    return int.from_bytes(hashlib.sha256(f"blendbench-device:{device}".encode()).digest()[:8], "big", signed=True)


@contextlib.contextmanager
def _device_locks(url: str, devices: list[str], wait_s: float, poll_s: float):
    """Session advisory locks, one per device, on a connection of their own held for the nightly
    (PostgreSQL frees them when the connection ends, so a killed nightly never leaves one behind)."""
    db = Database(url, app="blendbench nightly lock")
    try:
        for dev in sorted(set(devices)):      # one order everywhere: two nightlies never deadlock
            key, deadline = device_lock_key(dev), time.monotonic() + wait_s
            while not db.one("SELECT pg_try_advisory_lock(?) AS ok", (key,))["ok"]:
                if time.monotonic() >= deadline:
                    u = key & 0xFFFFFFFFFFFFFFFF
                    who = db.one("SELECT a.application_name AS app, a.client_addr AS addr FROM pg_locks l "
                                 "JOIN pg_stat_activity a ON a.pid = l.pid WHERE l.locktype = 'advisory' "
                                 "AND l.classid = ? AND l.objid = ? AND l.granted", (u >> 32, u & 0xFFFFFFFF))
                    holder = f"{who['app']} from {who['addr'] or 'a local socket'}" if who else "unknown session"
                    raise HistoryLocked(f"{db.label}: another nightly holds the lock of device {dev!r} ({holder}); "
                                        f"waited {wait_s:g} s, refusing to interleave")
                time.sleep(poll_s)
        yield
    finally:
        db.close()


@contextlib.contextmanager
def nightly_lock(db: str | Path, wait_s: float = 10.0, poll_s: float = 0.2, devices: list[str] | None = None,
                 reports: str | Path = "reports"):
    """Hold the nightly's locks (module docstring) for the ``with`` block."""
    if not is_postgres(db):
        with _file_lock(Path(str(sqlite_path(db)) + ".lock"), wait_s, poll_s, "history") as p:
            yield p
        return
    with _file_lock(Path(reports) / ".nightly.lock", wait_s, poll_s, "report folder") as p:
        with _device_locks(str(db), devices or [DEFAULT_DEVICE], wait_s, poll_s):
            yield p


def row_device(row: dict, run_device: str | None) -> str:
    """The device a row was measured on: its own ``device`` name, else its run's."""
    d = row.get("device")
    return d if isinstance(d, str) and d else (run_device or DEFAULT_DEVICE)


class History:
    """The store (module docstring). ``db``: a path or URL; ``create=False`` refuses a missing SQLite file."""

    def __init__(self, db: str | Path = DEFAULT_DB, create: bool = True):
        self.db = Database(db, create=create)
        self.path = self.db.label
        try:
            migrate(self.db)
        except BaseException:
            self.db.close()
            raise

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
        run_id = report["run_id"]
        with self.db.tx() as db:
            if db.one("SELECT 1 AS x FROM runs WHERE run_id=?", (run_id,)):
                raise BadInput(f"{self.path}: run {run_id} is already stored")
            db.execute(
                "INSERT INTO runs (run_id, created, stored, git_sha, mode, device, status, n_rows, n_ok, n_failed,"
                " n_skipped, n_lost, machine, versions, report_path) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (run_id, report.get("created") or _now(), _now(), report.get("git_sha"),
                 report.get("mode"), report.get("device"),
                 "failed: " + ", ".join(failed_steps) if failed_steps else "ok", len(statuses),
                 statuses.count("ok"), statuses.count("failed"), statuses.count("skipped"), statuses.count("lost"),
                 json.dumps(report.get("machine")), json.dumps(report.get("versions")),
                 str(report_path) if report_path else None))
            cols = ", ".join(ROW_FIELDS)
            for r in rows:
                vals = [r.get(f) for f in ROW_FIELDS] + [row_device(r, report.get("device")), run_id,
                                                         json.dumps(r, default=str)]
                row_id = db.one(f"INSERT INTO rows ({cols}, device, run_id, data) VALUES "
                                f"({', '.join('?' * len(vals))}) RETURNING id", vals)["id"]
                for i, x in enumerate(r.get("repeat_p50_ms") or []):
                    if x is not None:
                        db.execute("INSERT INTO repeats (row_id, idx, p50_ms) VALUES (?,?,?)", (row_id, i, float(x)))

    def set_comparison(self, run_id: str, comparison: dict) -> None:
        with self.db.tx() as db:
            db.execute("UPDATE runs SET regressions=?, summary=?, comparison=? WHERE run_id=?",
                       (comparison["regressions"], comparison["summary"],
                        json.dumps(comparison, default=str), run_id))

    def store_count(self, count: dict) -> None:
        """One instruction count (``harness.history.counts.count_record``: the variant's names and sha256,
        ``harness.timing.instructions.count_file``'s result, ``run_id`` / ``device`` when a nightly made it)."""
        cols = ("created", "run_id", "device", "model", "variant", "format", "precision", "backend", "threads",
                "sha256", "runtime_version", "valgrind_isa", "kernel_isa", "valgrind", "n1", "n2", "ir_n1",
                "ir_n2", "ir_per_invoke", "seconds")
        vals = [count.get(c) for c in cols]
        vals[0] = vals[0] or _now()
        extra = {k: v for k, v in count.items() if k not in cols}
        with self.db.tx() as db:
            db.execute(f"INSERT INTO instruction_counts ({', '.join(cols)}, data) VALUES "
                       f"({', '.join('?' * (len(cols) + 1))})", [*vals, json.dumps(extra, default=str)])

    def counts(self, model: str | None = None, variant: str | None = None, backend: str | None = None,
               valgrind_isa: str | None = None) -> list[dict]:
        """Stored instruction counts, oldest first, each with its ``data`` fields merged in."""
        q, args = "SELECT * FROM instruction_counts WHERE 1=1", []
        for col, val in (("model", model), ("variant", variant), ("backend", backend),
                         ("valgrind_isa", valgrind_isa)):
            if val is not None:
                q += f" AND {col}=?"
                args.append(val)
        out = []
        for rec in self.db.all(q + " ORDER BY created, id", args):
            data = json.loads(rec.pop("data") or "{}")
            out.append({**data, **rec})
        return out

    # ------------------------------------------------------------ reading
    def runs(self, mode: str | None = None, limit: int | None = None, exclude: str | None = None,
             device: str | None = None) -> list[dict]:
        """Stored runs, newest first; ``device``: only runs with rows of that device."""
        q, args = "SELECT * FROM runs WHERE 1=1", []
        if mode is not None:
            q += " AND mode=?"
            args.append(mode)
        if exclude is not None:
            q += " AND run_id<>?"
            args.append(exclude)
        if device is not None:
            q += " AND EXISTS (SELECT 1 FROM rows WHERE rows.run_id = runs.run_id AND rows.device=?)"
            args.append(device)
        q += " ORDER BY created DESC, stored DESC, run_id DESC"
        if limit is not None:
            q += " LIMIT ?"
            args.append(int(limit))
        out = self.db.all(q, args)
        for r in out:
            r["devices"] = [d["device"] for d in self.db.all(
                "SELECT DISTINCT device FROM rows WHERE run_id=? ORDER BY device", (r["run_id"],))]
        return out

    def run_rows(self, run_id: str, device: str | None = None) -> list[dict]:
        """The stored rows of a run (of one device), each with its ``repeat_p50_ms`` and ``device``."""
        q, args = "SELECT id, device, data FROM rows WHERE run_id=?", [run_id]
        if device is not None:
            q += " AND device=?"
            args.append(device)
        out = []
        for rec in self.db.all(q + " ORDER BY id", args):
            r = json.loads(rec["data"])
            r["device"] = rec["device"]
            r["repeat_p50_ms"] = [x["p50_ms"] for x in self.db.all(
                "SELECT p50_ms FROM repeats WHERE row_id=? ORDER BY idx", (rec["id"],))]
            out.append(r)
        return out

    def recent(self, k: int, mode: str | None = None, exclude: str | None = None,
               device: str | None = None) -> list[dict]:
        """The last k runs (newest first) as ``{"run_id", "created", "machine", "rows"}``; with ``device``, the
        last k runs that measured it and only its rows."""
        return [{"run_id": r["run_id"], "created": r["created"], "machine": json.loads(r["machine"] or "null"),
                 "rows": self.run_rows(r["run_id"], device)}
                for r in self.runs(mode=mode, limit=k, exclude=exclude, device=device)]

    def series(self, mode: str | None = None, limit: int | None = None,
               device: str | None = None) -> dict[tuple, list[tuple[str, float]]]:
        """(model, variant, backend, threads, device) -> [(run_id, p50_ms)] oldest first, ok rows only."""
        ids = [r["run_id"] for r in self.runs(mode=mode, limit=limit, device=device)][::-1]
        out: dict[tuple, list[tuple[str, float]]] = {}
        for run_id in ids:
            q, args = ("SELECT model, variant, backend, threads, device, p50_ms FROM rows WHERE run_id=? "
                       "AND status='ok' AND p50_ms IS NOT NULL", [run_id])
            if device is not None:
                q += " AND device=?"
                args.append(device)
            for rec in self.db.all(q + " ORDER BY id", args):
                key = (rec["model"], rec["variant"], rec["backend"], rec["threads"], rec["device"])
                out.setdefault(key, []).append((run_id, rec["p50_ms"]))
        return out

    def devices(self) -> list[str]:
        return [r["device"] for r in self.db.all("SELECT DISTINCT device FROM rows ORDER BY device")]

    def schema_version(self) -> int:
        from harness.history.migrations import current_version
        return current_version(self.db)

    def problems(self) -> list[str]:
        """Consistency of the stored runs (every run holds exactly the rows it counts), both dialects."""
        bad = self.db.all("SELECT runs.run_id AS run_id, runs.n_rows AS n, COUNT(rows.id) AS got FROM runs "
                          "LEFT JOIN rows ON rows.run_id = runs.run_id GROUP BY runs.run_id, runs.n_rows "
                          "HAVING COUNT(rows.id) <> runs.n_rows")
        return [f"run {b['run_id']}: {b['got']} rows stored, {b['n']} expected" for b in bad]

    def integrity(self) -> str:
        """"ok" or what is wrong: SQLite's integrity_check, then :meth:`problems`."""
        if self.db.dialect == "sqlite":
            res = self.db.one("PRAGMA integrity_check")
            first = next(iter(res.values()))
            if first != "ok":
                return first
        return "; ".join(self.problems()) or "ok"


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="microseconds")
