"""The job supervisor: one worker process per running job, at most `workers`, the rest queued in order."""
from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import threading
import time

from .files import DataDir
from .metrics import Metrics
from .store import JobStore, StoreError
from . import worker

__all__ = ["Supervisor"]

log = logging.getLogger("service.supervisor")


class Supervisor:
    """Start, watch, cancel and reap worker processes; expire old jobs.

    A background thread wakes on `poke()` (a new job, a cancellation) or every
    `tick_s` seconds: it reaps processes that ended (marking the job failed if the
    worker died without writing its result), starts the oldest queued jobs while
    fewer than `workers` run, and runs the retention sweep every `sweep_interval_s`.

    Parameters
    ----------
    store, data : JobStore, DataDir
    workers : int
        Jobs running at once (each one process).
    max_resolution : int
        Passed to the pipeline as its resolution cap.
    retention_hours, sweep_interval_s : float
        Finished jobs older than `retention_hours` are deleted by a sweep every `sweep_interval_s`.
    start_method : str
        multiprocessing start method ("forkserver" by default).
    job_timeout_s : float
        A job still running this long after its worker started is killed and marked failed
        with that reason (RECON_JOB_TIMEOUT_S).
    """

    def __init__(self, store: JobStore, data: DataDir, *, workers: int = 1, max_resolution: int = 512,
                 retention_hours: float = 72.0, sweep_interval_s: float = 60.0,
                 start_method: str = "forkserver", metrics: Metrics | None = None, tick_s: float = 0.2,
                 on_delete=None, job_timeout_s: float = 3600.0, scheduler: str = "", local_points: int = 0):
        self.store, self.data = store, data
        self.workers = int(workers)
        self.max_resolution = int(max_resolution)
        self.retention_s = float(retention_hours) * 3600.0
        self.sweep_interval_s = float(sweep_interval_s)
        self.metrics = metrics or Metrics()
        self.tick_s = tick_s
        self.on_delete = on_delete
        self.job_timeout_s = float(job_timeout_s)
        self.scheduler, self.local_points = str(scheduler), int(local_points)
        self.ctx = multiprocessing.get_context(start_method)
        if start_method == "forkserver":
            self.ctx.set_forkserver_preload(worker.PRELOAD)
        elif start_method == "fork":
            store.fork_guard = threading.RLock()  # see JobStore.fork_guard
        self.numba_threads = max(1, (os.cpu_count() or 1) // self.workers)
        self._procs: dict[str, tuple[multiprocessing.Process, str, float]] = {}  # process, token, start
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_sweep = 0.0

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Recover after a restart (re-queue what was running, drop orphans), then run the loop."""
        again = self.store.requeue_running()
        if again:
            log.warning("re-queued %d job(s) left running by a previous server: %s", len(again), ", ".join(again))
        self.data.sweep_orphans(self.store.ids(), older_than_s=0.0)
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="job-supervisor", daemon=True)
        self._thread.start()

    def stop(self, *, timeout: float = 5.0) -> None:
        """Stop the loop and terminate running workers; their jobs stay 'running' and re-run on restart."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        with self._lock:
            procs = list(self._procs.values())
            self._procs.clear()
        for p, *_ in procs:
            p.terminate()
        for p, *_ in procs:
            p.join(timeout)
            if p.is_alive():
                p.kill()
                p.join(timeout)
        self.store.requeue_running()

    def poke(self) -> None:
        self._wake.set()

    def running(self) -> list[str]:
        with self._lock:
            return list(self._procs)

    # -- the loop ------------------------------------------------------------------------
    def _loop(self) -> None:
        store_down_logged = 0.0
        while not self._stop.is_set():
            try:
                self.step()
                store_down_logged = 0.0
            except StoreError as exc:  # a damaged or full database: say so once a minute, not every tick
                if time.monotonic() - store_down_logged > 60.0:
                    store_down_logged = time.monotonic()
                    log.error("supervisor: the job store is unavailable (%s); no job starts until it recovers", exc)
            except Exception:  # the loop must survive anything (a locked database, a failed fork)
                log.exception("supervisor step failed")
            self._wake.wait(self.tick_s)
            self._wake.clear()

    def step(self) -> None:
        """One round: stop jobs past their time limit, reap, start, sweep."""
        self._expire_running()
        self._reap()
        self._start_queued()
        if time.monotonic() - self._last_sweep >= self.sweep_interval_s:
            self._last_sweep = time.monotonic()
            self.sweep()

    def _expire_running(self) -> None:
        """Kill the worker of every job running longer than `job_timeout_s`; the job fails naming the limit."""
        now = time.monotonic()
        with self._lock:
            late = [(jid, p, tok, now - t0) for jid, (p, tok, t0) in self._procs.items()
                    if now - t0 > self.job_timeout_s and p.is_alive()]
        for jid, p, tok, ran in late:
            message = (f"the reconstruction ran {ran:.0f} s, past the limit RECON_JOB_TIMEOUT_S="
                       f"{self.job_timeout_s:g} s, and was stopped")
            if self.store.fail_if_running(jid, tok, message):  # first: the reaper must not call it a crash
                log.error("job %s: %s", jid, message)
            p.kill()
            p.join(5)

    def _reap(self) -> None:
        with self._lock:
            done = [(jid, p, tok) for jid, (p, tok, _) in self._procs.items() if not p.is_alive()]
            for jid, _, _ in done:
                del self._procs[jid]
        for jid, p, tok in done:
            p.join()
            code = p.exitcode
            if self.store.fail_if_running(jid, tok, f"worker process exited unexpectedly (exit code {code})"):
                log.error("job %s: worker exited with code %s without a result", jid, code)
            row = self.store.get(jid)
            if row is not None and row.status in ("succeeded", "failed"):
                self.metrics.observe_job(row)

    def _start_queued(self) -> None:
        with self._lock:
            while len(self._procs) < self.workers and not self._stop.is_set():
                row = self.store.claim_next()
                if row is None:
                    return
                args = (str(self.store.path), str(self.data.job_dir(row.id)), row.id, row.token,
                        self.max_resolution, self.numba_threads, self.scheduler, self.local_points)
                try:
                    p = self.ctx.Process(target=worker.run_job, args=args, name=f"recon-job-{row.id[:8]}",
                                         daemon=True)
                    with self.store.fork_guard or contextlib.nullcontext():
                        p.start()
                except Exception as exc:
                    log.exception("could not start a worker for job %s", row.id)
                    self.store.fail_if_running(row.id, row.token, f"could not start a worker process: {exc}")
                    continue
                self._procs[row.id] = (p, row.token, time.monotonic())
                log.info("job %s: started worker pid %s", row.id, p.pid)

    def cancel(self, job_id: str, *, timeout: float = 5.0) -> bool:
        """Stop the worker of `job_id` if one runs (SIGTERM, then SIGKILL); True if one was stopped."""
        with self._lock:
            entry = self._procs.pop(job_id, None)
        if entry is None:
            return False
        p = entry[0]
        p.terminate()
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join(timeout)
        self._wake.set()
        return True

    def sweep(self, now: float | None = None) -> list[str]:
        """Delete finished jobs older than the retention time, their files and orphaned files."""
        now = time.time() if now is None else now
        gone = []
        for jid in self.store.expired(now - self.retention_s):
            self.data.remove_job(jid)
            self.store.delete(jid)
            if self.on_delete is not None:
                self.on_delete(jid)
            gone.append(jid)
        if gone:
            log.info("retention sweep deleted %d job(s)", len(gone))
        self.data.sweep_orphans(self.store.ids())
        return gone
