"""One connection to the history database, SQLite or PostgreSQL, chosen by URL.

``sqlite:///reports/history.sqlite`` (relative path), ``sqlite:////abs/path.sqlite``
or a bare path: the embedded default, one machine. ``postgresql://user@host:port/db``
(also ``postgres://``): one history shared by every host of a team. :class:`Database`
hides the few differences the history needs: the placeholder style (``?`` is written
everywhere and turned into ``%s`` for psycopg), explicit transactions (``tx()``), and
the dialect name the migrations pick their SQL by. psycopg is imported only for a
PostgreSQL URL.
"""
from __future__ import annotations

import contextlib
import os
import re
import socket
import sqlite3
from pathlib import Path

from models.errors import BadInput

SQLITE_PREFIX = "sqlite://"
PG_PREFIXES = ("postgresql://", "postgres://")


def is_postgres(url: str | Path) -> bool:
    return str(url).startswith(PG_PREFIXES)


def sqlite_path(url: str | Path) -> Path:
    """The file of a ``sqlite:///`` URL or a bare path."""
    s = str(url)
    if s.startswith(SQLITE_PREFIX):
        rest = s[len(SQLITE_PREFIX):]
        if not rest.startswith("/"):
            raise BadInput(f"--db {s}: a SQLite URL is sqlite:///relative/path or sqlite:////absolute/path")
        return Path(rest[1:])
    if "://" in s:
        raise BadInput(f"--db {s}: unknown database URL scheme (use sqlite:///path or postgresql://...)")
    return Path(s)


def redact(url: str | Path) -> str:
    """The URL without its password, for messages and reports."""
    return re.sub(r"(://[^:/@]+):[^@/]*@", r"\1:***@", str(url))


class Database:
    """A connection in autocommit mode; writes go through :meth:`tx` (one transaction)."""

    def __init__(self, url: str | Path, create: bool = True, app: str = "blendbench"):
        self.url = str(url)
        self.label = redact(url)
        if is_postgres(url):
            self.dialect = "postgresql"
            self.conn = _connect_pg(self.url, app)
        else:
            self.dialect = "sqlite"
            path = sqlite_path(url)
            self.label = str(path)
            if not create and not path.is_file():
                raise BadInput(f"{path}: no history database (run `blendbench nightly` first)")
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self.conn = sqlite3.connect(path, timeout=30.0, isolation_level=None)
                self.conn.row_factory = sqlite3.Row
                self.conn.execute("PRAGMA journal_mode=WAL")
                self.conn.execute("PRAGMA synchronous=FULL")
                self.conn.execute("PRAGMA foreign_keys=ON")
            except sqlite3.DatabaseError as e:
                raise BadInput(f"{path}: not a usable SQLite history database ({e})") from None

    def _sql(self, q: str) -> str:
        return q.replace("?", "%s") if self.dialect == "postgresql" else q

    def execute(self, q: str, args=()):
        return self.conn.execute(self._sql(q), tuple(args))

    def one(self, q: str, args=()) -> dict | None:
        r = self.execute(q, args).fetchone()
        return None if r is None else dict(r)

    def all(self, q: str, args=()) -> list[dict]:
        return [dict(r) for r in self.execute(q, args).fetchall()]

    def script(self, sql: str) -> None:
        """Several statements (a migration), inside the caller's transaction."""
        for stmt in (s.strip() for s in sql.split(";")):
            if stmt:
                self.conn.execute(stmt)

    @contextlib.contextmanager
    def tx(self):
        """One transaction: all of it or nothing (SQLite: BEGIN IMMEDIATE, one writer at a time)."""
        if self.dialect == "postgresql":
            with self.conn.transaction():
                yield self
            return
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield self
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def close(self) -> None:
        self.conn.close()


def _connect_pg(url: str, app: str):
    try:
        import psycopg
        from psycopg.rows import dict_row
    except ImportError:
        raise BadInput(f"--db {redact(url)}: PostgreSQL needs the psycopg package "
                       "(pip install 'psycopg[binary]')") from None
    name = f"{app} pid {os.getpid()} on {socket.gethostname()}"[:63]
    try:
        return psycopg.connect(url, autocommit=True, row_factory=dict_row, connect_timeout=10,
                               application_name=name)
    except psycopg.Error as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise BadInput(f"--db {redact(url)}: cannot connect to PostgreSQL ({first})") from None
