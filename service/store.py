"""The job table: one SQLite database (stdlib sqlite3, WAL) shared by the server and its workers."""
from __future__ import annotations

import functools
import json
import secrets
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["JobStore", "JobRow", "STATES", "TERMINAL", "ACTIVE"]

STATES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = ("succeeded", "failed", "cancelled")
ACTIVE = ("queued", "running")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    owner        TEXT NOT NULL DEFAULT '',
    status       TEXT NOT NULL,
    stage        TEXT,
    progress     REAL NOT NULL DEFAULT 0,
    parameters   TEXT NOT NULL DEFAULT '{}',
    format       TEXT,
    filename     TEXT,
    upload_bytes INTEGER NOT NULL DEFAULT 0,
    sha256       TEXT,
    points       INTEGER,
    stats        TEXT NOT NULL DEFAULT '{}',
    timings      TEXT NOT NULL DEFAULT '{}',
    error        TEXT,
    created_at   REAL NOT NULL,
    updated_at   REAL NOT NULL,
    started_at   REAL,
    finished_at  REAL,
    attempts     INTEGER NOT NULL DEFAULT 0,
    token        TEXT
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status, seq);
CREATE INDEX IF NOT EXISTS jobs_owner ON jobs(owner, seq);
"""


@dataclass(frozen=True)
class JobRow:
    """One job as stored (times are UNIX seconds)."""

    seq: int
    id: str
    owner: str
    status: str
    stage: str | None
    progress: float
    parameters: dict
    format: str | None
    filename: str | None
    upload_bytes: int
    sha256: str | None
    points: int | None
    stats: dict
    timings: dict
    error: str | None
    created_at: float
    updated_at: float
    started_at: float | None
    finished_at: float | None
    attempts: int
    token: str | None = field(default=None, repr=False)

    @classmethod
    def from_sql(cls, r: sqlite3.Row) -> "JobRow":
        d = dict(r)
        for k in ("parameters", "stats", "timings"):
            d[k] = json.loads(d[k] or "{}")
        return cls(**d)


def connect(path: Path | str) -> sqlite3.Connection:
    """A connection with the settings every user of the database needs (WAL, busy timeout)."""
    con = sqlite3.connect(str(path), timeout=30.0, isolation_level=None, check_same_thread=False)
    con.row_factory = sqlite3.Row
    con.execute("PRAGMA busy_timeout = 30000")
    con.execute("PRAGMA journal_mode = WAL")
    con.execute("PRAGMA synchronous = NORMAL")
    return con


def _guarded(method):
    """Run a JobStore method under its fork guard, when it has one (see `JobStore.fork_guard`)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        guard = self.fork_guard
        if guard is None:
            return method(self, *args, **kwargs)
        with guard:
            return method(self, *args, **kwargs)

    return wrapper


class JobStore:
    """Job rows in SQLite; one connection per thread, autocommit (every write is durable on return).

    Parameters
    ----------
    path : path
        The database file; created with its schema if missing.
    """

    #: With the "fork" start method (the tests'), the supervisor forks while other threads of
    #: the server may be inside SQLite; a child that inherits one of SQLite's mutexes held
    #: hangs on its first connect (seen: a job stuck at "starting" for a minute, now and then).
    #: The supervisor then sets this lock and forks holding it; every method here holds it
    #: too. None (forkserver, spawn: the children start clean) costs nothing.
    fork_guard: threading.RLock | None = None

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._con().executescript(_SCHEMA)

    def _con(self) -> sqlite3.Connection:
        con = getattr(self._local, "con", None)
        if con is None:
            con = self._local.con = connect(self.path)
        return con

    # -- creation and reading -------------------------------------------------------------
    @_guarded
    def create(self, *, owner: str, parameters: dict, format: str | None, filename: str | None,
               upload_bytes: int, sha256: str, points: int | None, job_id: str | None = None) -> JobRow:
        """Insert a queued job and return it (committed when this returns)."""
        now = time.time()
        job_id = job_id or new_id()
        self._con().execute(
            "INSERT INTO jobs (id, owner, status, stage, progress, parameters, format, filename, upload_bytes,"
            " sha256, points, created_at, updated_at) VALUES (?, ?, 'queued', 'queued', 0, ?, ?, ?, ?, ?, ?, ?, ?)",
            (job_id, owner, json.dumps(parameters), format, filename, int(upload_bytes), sha256, points, now, now))
        return self.get(job_id)

    @_guarded
    def get(self, job_id: str, owner: str | None = None) -> JobRow | None:
        """The job, or None if it does not exist or belongs to another owner (when `owner` is given)."""
        if owner is None:
            r = self._con().execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        else:
            r = self._con().execute("SELECT * FROM jobs WHERE id = ? AND owner = ?", (job_id, owner)).fetchone()
        return None if r is None else JobRow.from_sql(r)

    @_guarded
    def list(self, *, owner: str | None, limit: int, offset: int = 0, before_seq: int | None = None,
             status: str | None = None) -> tuple[list[JobRow], int]:
        """Jobs newest first and the total count matching the filters (ignoring the page)."""
        where, args = [], []
        if owner is not None:
            where.append("owner = ?"); args.append(owner)  # noqa: E702
        if status is not None:
            where.append("status = ?"); args.append(status)  # noqa: E702
        w = (" WHERE " + " AND ".join(where)) if where else ""
        con = self._con()
        total = con.execute(f"SELECT COUNT(*) FROM jobs{w}", args).fetchone()[0]
        page_where = list(where)
        page_args = list(args)
        if before_seq is not None:
            page_where.append("seq < ?"); page_args.append(before_seq)  # noqa: E702
        pw = (" WHERE " + " AND ".join(page_where)) if page_where else ""
        rows = con.execute(f"SELECT * FROM jobs{pw} ORDER BY seq DESC LIMIT ? OFFSET ?",
                           (*page_args, int(limit), int(offset))).fetchall()
        return [JobRow.from_sql(r) for r in rows], int(total)

    @_guarded
    def counts(self) -> dict[str, int]:
        """Number of jobs in each state (every state present, zero when none)."""
        out = {s: 0 for s in STATES}
        for status, n in self._con().execute("SELECT status, COUNT(*) FROM jobs GROUP BY status"):
            out[status] = int(n)
        return out

    # -- the supervisor's transitions -----------------------------------------------------
    @_guarded
    def claim_next(self) -> JobRow | None:
        """Mark the oldest queued job running with a fresh token and return it (None if none)."""
        now = time.time()
        token = secrets.token_hex(8)
        r = self._con().execute(
            "UPDATE jobs SET status = 'running', stage = 'starting', progress = 0, token = ?,"
            " attempts = attempts + 1, started_at = ?, updated_at = ?, error = NULL"
            " WHERE seq = (SELECT seq FROM jobs WHERE status = 'queued' ORDER BY seq LIMIT 1)"
            " AND status = 'queued' RETURNING *", (token, now, now)).fetchone()
        return None if r is None else JobRow.from_sql(r)

    @_guarded
    def requeue_running(self) -> list[str]:
        """After a restart: every job left running goes back to the queue (same place in line)."""
        now = time.time()
        rows = self._con().execute(
            "UPDATE jobs SET status = 'queued', stage = 'queued', progress = 0, token = NULL, updated_at = ?"
            " WHERE status = 'running' RETURNING id", (now,)).fetchall()
        return [r[0] for r in rows]

    @_guarded
    def fail_if_running(self, job_id: str, token: str, message: str) -> bool:
        """Mark a job failed if the given run still owns it (a worker that died without a word)."""
        now = time.time()
        cur = self._con().execute(
            "UPDATE jobs SET status = 'failed', error = ?, updated_at = ?, finished_at = ?, token = NULL"
            " WHERE id = ? AND token = ? AND status = 'running'", (message, now, now, job_id, token))
        return cur.rowcount == 1

    @_guarded
    def cancel(self, job_id: str) -> bool:
        """Mark a queued or running job cancelled; False when it was already finished."""
        now = time.time()
        cur = self._con().execute(
            "UPDATE jobs SET status = 'cancelled', stage = 'cancelled', token = NULL, updated_at = ?,"
            " finished_at = ?, error = 'cancelled by the client' WHERE id = ? AND status IN ('queued', 'running')",
            (now, now, job_id))
        return cur.rowcount == 1

    @_guarded
    def delete(self, job_id: str) -> bool:
        return self._con().execute("DELETE FROM jobs WHERE id = ?", (job_id,)).rowcount == 1

    @_guarded
    def expired(self, before: float) -> list[str]:
        """Ids of finished jobs last updated before the UNIX time `before`."""
        rows = self._con().execute(
            "SELECT id FROM jobs WHERE status IN ('succeeded', 'failed', 'cancelled') AND updated_at < ?",
            (before,)).fetchall()
        return [r[0] for r in rows]

    @_guarded
    def ids(self) -> set[str]:
        return {r[0] for r in self._con().execute("SELECT id FROM jobs")}

    @_guarded
    def close(self) -> None:
        con = getattr(self._local, "con", None)
        if con is not None:
            con.close()
            self._local.con = None


class RunHandle:
    """The worker's side: writes that land only while its run (token) still owns the job."""

    def __init__(self, path: Path | str, job_id: str, token: str):
        self.con = connect(path)
        self.job_id = job_id
        self.token = token

    def update(self, **fields) -> bool:
        """Set columns (dicts stored as JSON); False when the run no longer owns the job."""
        fields["updated_at"] = time.time()
        cols, args = [], []
        for k, v in fields.items():
            cols.append(f"{k} = ?")
            args.append(json.dumps(v) if isinstance(v, dict) else v)
        cur = self.con.execute(
            f"UPDATE jobs SET {', '.join(cols)} WHERE id = ? AND token = ? AND status = 'running'",
            (*args, self.job_id, self.token))
        return cur.rowcount == 1

    def finish(self, status: str, **fields) -> bool:
        now = time.time()
        return self.update(status=status, finished_at=now, **fields)

    def row(self) -> JobRow | None:
        r = self.con.execute("SELECT * FROM jobs WHERE id = ?", (self.job_id,)).fetchone()
        return None if r is None else JobRow.from_sql(r)


def new_id() -> str:
    return uuid.uuid4().hex
