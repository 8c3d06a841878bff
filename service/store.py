"""The job table: one SQLite database (stdlib sqlite3, WAL) shared by the server and its workers.

Errors: a `JobStore` method that meets a damaged database (SQLITE_CORRUPT, SQLITE_NOTADB, an I/O
error) raises `StoreUnavailable` and marks the store unhealthy until an integrity check
(`JobStore.health`) passes again; a full disk raises `StorageFull`. The service answers them
503 and 507.
"""
from __future__ import annotations

import contextlib
import functools
import json
import logging
import secrets
import sqlite3
import threading
import time
import uuid
import weakref
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["JobStore", "JobRow", "STATES", "TERMINAL", "ACTIVE", "StoreError", "StoreUnavailable",
           "StorageFull"]

log = logging.getLogger("service.store")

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


class StoreError(Exception):
    """The job database cannot do what was asked (the base of the two below)."""


class StoreUnavailable(StoreError):
    """The job database is damaged, unreadable or locked: nothing can be read or queued (HTTP 503)."""


class StorageFull(StoreError):
    """The disk of the job database is full (HTTP 507)."""


# Primary SQLite result codes (https://sqlite.org/rescode.html).
_SQLITE_BUSY, _SQLITE_LOCKED, _SQLITE_IOERR, _SQLITE_CORRUPT = 5, 6, 10, 11
_SQLITE_FULL, _SQLITE_CANTOPEN, _SQLITE_NOTADB = 13, 14, 26
#: Codes that say the database itself is damaged or unreachable: they mark the store unhealthy.
_FAULT_CODES = {_SQLITE_IOERR, _SQLITE_CORRUPT, _SQLITE_CANTOPEN, _SQLITE_NOTADB}
_WORDS = {"database disk image is malformed": _SQLITE_CORRUPT, "file is not a database": _SQLITE_NOTADB,
          "disk i/o error": _SQLITE_IOERR, "database or disk is full": _SQLITE_FULL,
          "database is locked": _SQLITE_BUSY, "unable to open database file": _SQLITE_CANTOPEN}


def _primary_code(exc: sqlite3.Error) -> int | None:
    code = getattr(exc, "sqlite_errorcode", None)
    if isinstance(code, int):
        return code & 0xFF
    text = str(exc).lower()
    return next((c for w, c in _WORDS.items() if w in text), None)


def connect(path: Path | str) -> sqlite3.Connection:
    """A connection with the settings every user of the database needs (WAL, busy timeout)."""
    con = sqlite3.connect(str(path), timeout=30.0, isolation_level=None, check_same_thread=False)
    con.row_factory = sqlite3.Row
    con.execute("PRAGMA busy_timeout = 30000")
    con.execute("PRAGMA journal_mode = WAL")
    con.execute("PRAGMA synchronous = NORMAL")
    return con


def _guarded(method):
    """Run a JobStore method under its fork guard, when it has one (see `JobStore.fork_guard`),
    turning SQLite errors of a damaged, locked or full database into `StoreError`s."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            guard = self.fork_guard
            if guard is None:
                return method(self, *args, **kwargs)
            with guard:
                return method(self, *args, **kwargs)
        except sqlite3.DatabaseError as exc:
            err = self._translate(exc, method.__name__)
            if err is None:
                raise
            raise err from exc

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

    #: Seconds a `health` result (PRAGMA quick_check) is reused before the next check.
    check_interval_s: float = 30.0
    #: After an operation failed on a database whose last check passed, seconds before a new
    #: check may clear that fault (a transient error need not keep the store out for 30 s).
    recheck_s: float = 2.0

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        # Every connection opened, by any thread: id -> (that thread, the connection). close()
        # checkpoints the WAL and closes them all; those of threads that ended are closed as
        # new ones open (the server's threadpool threads come and go).
        self._cons: dict[int, tuple[weakref.ref, sqlite3.Connection]] = {}
        self._cons_lock = threading.Lock()
        self._generation = 0  # bumped by close(): a thread's older connection is not used again
        # Health: the last failure seen by an operation and the last integrity check.
        self._fault: str | None = None
        self._fault_at = 0.0
        self._check_lock = threading.Lock()
        self._checked_at: float | None = None
        self._check_error: str | None = None
        self._con().executescript(_SCHEMA)

    def _con(self) -> sqlite3.Connection:
        local = self._local
        con = getattr(local, "con", None)
        if con is None or getattr(local, "generation", None) != self._generation:
            con = connect(self.path)
            local.con, local.generation = con, self._generation
            with self._cons_lock:
                dead = [k for k, (t, _) in self._cons.items() if (th := t()) is None or not th.is_alive()]
                stale = [self._cons.pop(k)[1] for k in dead]
                self._cons[id(con)] = (weakref.ref(threading.current_thread()), con)
            for c in stale:
                _close_quietly(c)
        return con

    # -- errors and health ---------------------------------------------------------------
    def _translate(self, exc: sqlite3.DatabaseError, what: str) -> StoreError | None:
        """The StoreError for a SQLite error (noting a fault), or None for one to raise as it is."""
        code = _primary_code(exc)
        if code == _SQLITE_FULL:
            return StorageFull(f"the disk of the job database is full ({exc}); free space on the server")
        if code in (_SQLITE_BUSY, _SQLITE_LOCKED):
            return StoreUnavailable(f"the job database is busy ({exc}); try again")
        if code in _FAULT_CODES:
            self._note_fault(f"{exc} (in {what})")
            return StoreUnavailable(f"the job store is unavailable: {exc}")
        return None

    def _note_fault(self, reason: str) -> None:
        if self._fault is None:
            log.error("job database %s: %s; the store reports unhealthy until an integrity check passes",
                      self.path, reason)
        self._fault, self._fault_at = reason, time.monotonic()

    def health(self) -> tuple[bool, str | None]:
        """(True, None) when the database is usable, else (False, a short reason).

        Unhealthy after any operation met a damaged database, until an integrity check
        (``PRAGMA quick_check``) started after that failure passes. The check runs at most
        every `check_interval_s` seconds (`recheck_s` after a failure); in between, and while
        another thread runs it, the last result is answered.
        """
        now = time.monotonic()
        last = self._checked_at
        due = last is None or now - last >= self.check_interval_s or (
            self._fault is not None and self._check_error is None and self._fault_at >= last
            and now - last >= self.recheck_s)
        if due and self._check_lock.acquire(blocking=last is None):
            try:
                self._run_check()
            finally:
                self._check_lock.release()
        if self._check_error is not None:
            return False, self._check_error
        if self._fault is not None:
            return False, self._fault
        return True, None

    def _run_check(self) -> None:
        started = time.monotonic()
        try:
            with self.fork_guard or contextlib.nullcontext():
                rows = [r[0] for r in self._con().execute("PRAGMA quick_check(1)").fetchall()]
            error = None if rows == ["ok"] else "integrity check: " + "; ".join(
                " ".join(str(r).split()) for r in rows)[:300]
        except sqlite3.DatabaseError as exc:
            error = f"integrity check: {exc}"
        self._checked_at = started  # a failure after this moment is not cleared by this check
        if error is not None and self._check_error is None and self._fault is None:
            log.error("job database %s: %s; the store reports unhealthy until an integrity check passes",
                      self.path, error)
        self._check_error = error
        if error is None and self._fault is not None and self._fault_at <= started:
            log.warning("job database %s passed its integrity check: healthy again", self.path)
            self._fault = None

    def _require_healthy(self) -> None:
        """Refuse (StoreUnavailable) while the store is unhealthy (a failure not cleared by a check)."""
        if self._fault is not None or self._check_error is not None:
            ok, reason = self.health()
            if not ok:
                raise StoreUnavailable(f"the job store is unavailable: {reason}")

    # -- creation and reading -------------------------------------------------------------
    @_guarded
    def create(self, *, owner: str, parameters: dict, format: str | None, filename: str | None,
               upload_bytes: int, sha256: str, points: int | None, job_id: str | None = None) -> JobRow:
        """Insert a queued job and return it (committed when this returns).

        The row commits only once it reads back through the supervisor's queue (the status
        index `claim_next` walks, with every queued row ahead of it): a job that could never
        be claimed is not acknowledged. Raises `StoreUnavailable` (nothing committed) when the
        database is damaged, `StorageFull` when its disk is.
        """
        self._require_healthy()
        now = time.time()
        job_id = job_id or new_id()
        con = self._con()
        con.execute("BEGIN IMMEDIATE")
        try:
            con.execute(
                "INSERT INTO jobs (id, owner, status, stage, progress, parameters, format, filename, upload_bytes,"
                " sha256, points, created_at, updated_at) VALUES (?, ?, 'queued', 'queued', 0, ?, ?, ?, ?, ?, ?, ?, ?)",
                (job_id, owner, json.dumps(parameters), format, filename, int(upload_bytes), sha256, points, now,
                 now))
            r = con.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
            # What claim_next reads before it reaches this job: the queue (status, seq) up to it
            # and each of those rows (length(parameters) makes SQLite read the row itself).
            last, _ = con.execute("SELECT MAX(seq), TOTAL(length(parameters)) FROM jobs"
                                  " WHERE status = 'queued' AND seq <= ?", (r["seq"],)).fetchone()
            if last != r["seq"]:
                self._note_fault(f"a new job is not in the queue index (seq {r['seq']}, found {last})")
                raise StoreUnavailable("the job store is unavailable: the new job does not read back from "
                                       "the queue")
            con.execute("COMMIT")
        except BaseException:
            _rollback(con)
            raise
        return JobRow.from_sql(r)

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
        """Checkpoint the WAL into the database file (TRUNCATE) and close every connection this
        store opened, in any thread. A later call opens new ones."""
        with self._cons_lock:
            cons = [c for _, c in self._cons.values()]
            self._cons.clear()
            self._generation += 1
        self._local.con = None
        for c in cons:
            _close_quietly(c)
        try:
            con = connect(self.path)
        except sqlite3.Error as exc:
            log.warning("job database %s: no checkpoint at close: %s", self.path, exc)
            return
        try:
            con.execute("PRAGMA busy_timeout = 5000")
            busy, frames, done = con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
            if busy:
                log.warning("job database %s: WAL checkpoint at close incomplete (%s of %s frames; another "
                            "process still reads it)", self.path, done, frames)
        except sqlite3.Error as exc:
            log.warning("job database %s: WAL checkpoint at close failed: %s", self.path, exc)
        finally:
            _close_quietly(con)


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


def _close_quietly(con: sqlite3.Connection) -> None:
    try:
        con.close()
    except sqlite3.Error:
        pass


def _rollback(con: sqlite3.Connection) -> None:
    try:
        if con.in_transaction:
            con.execute("ROLLBACK")
    except sqlite3.Error:
        pass
