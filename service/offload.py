"""Work the web process must never do itself, done by a small pool of helper processes.

Checking an uploaded cloud (parsing it), building a job's MLS field, ray casting, converting
a mesh to another format and drawing an error picture all cost seconds to minutes of CPU and
up to gigabytes of memory. Run in the web process they stall every other request (a 2048²
implicit render of a 3,000-point job took 210 s in the server process and kept burning CPU
after its client had gone). Here each runs in one of `size` long-lived helper processes:

- a task still running after `timeout_s` is stopped (its process killed and replaced) and
  answered 503 ``render_timeout`` naming RECON_RENDER_TIMEOUT_S;
- a task whose client disconnects is stopped the same way;
- a helper that dies (out of memory, a crash) is replaced; its task answers 503;
- each helper keeps its own small LRU cache of loaded meshes and built fields, so orbiting
  an implicit surface builds its field once.

Why not `concurrent.futures.ProcessPoolExecutor`: it cannot stop one running task (cancel
only works before a task starts), and a killed worker breaks the whole pool. Dask is for
the reconstruction itself (issue 9); this pool is the minimum that can kill one task.
"""
from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import threading
import time
import traceback
from collections import OrderedDict

from anyio import to_thread

from .errors import ApiError

__all__ = ["Offload", "LRUCache"]

log = logging.getLogger("service.offload")

#: Niceness added to the helper processes (as the job workers): requests stay quick.
HELPER_NICE = 5
#: How often a waiting request checks whether its client is still there, in seconds.
_POLL_S = 0.25
#: Longest a new helper process may take to start (the forkserver's first start imports the library).
_START_S = 300.0


class LRUCache:
    """A small least-recently-used map (one per helper process; `get_or_build` builds on a miss)."""

    def __init__(self, size: int):
        self.size = int(size)
        self._d: OrderedDict = OrderedDict()
        self.hits = self.misses = 0

    def get_or_build(self, key, build):
        if key in self._d:
            self._d.move_to_end(key)
            self.hits += 1
            return self._d[key]
        self.misses += 1
        value = build()
        self._d[key] = value
        while len(self._d) > self.size:
            self._d.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._d)


# -- the helper process -------------------------------------------------------------------
def _watch_parent() -> None:
    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:  # pragma: no cover
        return

    def watch():
        from multiprocessing.connection import wait

        wait([parent.sentinel])
        os._exit(3)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _helper_main(conn, cache_size: int, tasks_module: str = "service.tasks") -> None:
    """Serve tasks from `conn` until the web process closes it: ("ok", result, stats),
    ("api", (status, error, detail, extra), stats) or ("error", text, stats)."""
    _watch_parent()
    try:
        os.nice(HELPER_NICE)
    except OSError:  # pragma: no cover
        pass
    import importlib

    tasks = importlib.import_module(tasks_module)
    cache = LRUCache(cache_size)
    conn.send(("ready", os.getpid()))
    while True:
        try:
            name, args, kwargs = conn.recv()
        except (EOFError, OSError):
            return
        try:
            reply = ("ok", getattr(tasks, name)(cache, *args, **kwargs))
        except ApiError as exc:
            reply = ("api", (exc.status, exc.error, exc.detail, exc.extra))
        except BaseException as exc:  # noqa: BLE001 - the web process must hear of anything
            log.error("helper task %s failed:\n%s", name, traceback.format_exc())
            reply = ("error", f"{type(exc).__name__}: {exc}")
        stats = {"hits": cache.hits, "misses": cache.misses, "pid": os.getpid()}
        try:
            conn.send((*reply, stats))
        except (OSError, ValueError):
            return


# -- the web process's side ---------------------------------------------------------------
class _Slot:
    def __init__(self, ctx, cache_size: int, tasks: str):
        self.ctx, self.cache_size, self.tasks = ctx, cache_size, tasks
        self.proc = None
        self.conn = None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def start(self) -> None:
        """Start the helper process (blocking: call in a thread; the first start of a
        forkserver imports the library, seconds)."""
        parent, child = self.ctx.Pipe(duplex=True)
        p = self.ctx.Process(target=_helper_main, args=(child, self.cache_size, self.tasks), name="recon-helper", daemon=True)
        p.start()
        child.close()
        self.proc, self.conn = p, parent
        # The forkserver answers at once but may still be importing the library (seconds, its
        # first time): wait for the helper's word, so that time never counts against a task.
        if not parent.poll(_START_S) or parent.recv()[0] != "ready":
            self.kill()
            raise ApiError(503, "helper_failed", "a helper process did not start", retry_after_s=5)

    def kill(self) -> None:
        p, conn, self.proc, self.conn = self.proc, self.conn, None, None
        if conn is not None:
            conn.close()
        if p is not None:
            p.kill()
            p.join(5)


class Offload:
    """`size` helper processes; `await run(task, *args, request=...)` runs one task in one of them.

    Parameters
    ----------
    size : int
        Helper processes (RECON_RENDER_WORKERS); a request waits for a free one.
    start_method : str
        multiprocessing start method (the supervisor's: the forkserver is shared).
    timeout_s : float
        Longest a task may run, and longest it may wait for a free helper (RECON_RENDER_TIMEOUT_S).
    cache_size : int
        Jobs whose mesh / field each helper keeps (RECON_RENDER_CACHE_SIZE).
    tasks : str
        The module whose functions `run` calls by name (tests use their own).
    """

    def __init__(self, size: int = 1, *, start_method: str = "forkserver", timeout_s: float = 60.0,
                 cache_size: int = 4, tasks: str = "service.tasks"):
        self.ctx = multiprocessing.get_context(start_method)
        self.timeout_s = float(timeout_s)
        self._slots = [_Slot(self.ctx, cache_size, tasks) for _ in range(int(size))]
        self._free: asyncio.Queue | None = None
        self.stats: dict[int, dict] = {}  # the last cache figures each helper sent, by pid
        self.timeouts = 0

    def _queue(self) -> asyncio.Queue:
        if self._free is None:  # made on first use, inside the server's event loop
            self._free = asyncio.Queue()
            for s in self._slots:
                self._free.put_nowait(s)
        return self._free

    @property
    def field_builds(self) -> int:
        """Cache misses of every helper so far (a test counts field and mesh builds with it)."""
        return sum(s.get("misses", 0) for s in self.stats.values())

    def close(self) -> None:
        for s in self._slots:
            s.kill()

    async def warm(self) -> None:
        """Start every helper now (the server's start-up calls it in the background), so the first
        upload does not wait for the forkserver to import the library."""
        queue = self._queue()
        for _ in range(len(self._slots)):
            slot = await queue.get()
            try:
                if not slot.alive():
                    await to_thread.run_sync(slot.start)
            except Exception:  # noqa: BLE001 - a request will try again and answer for it
                log.warning("could not start a helper process in advance", exc_info=True)
                slot.kill()
            finally:
                queue.put_nowait(slot)

    async def run(self, task: str, *args, request=None, timeout_s: float | None = None, **kwargs):
        """Run `<tasks module>.<task>(cache, *args, **kwargs)` in a helper process and return its result.

        Raises
        ------
        ApiError
            What the task raised (same status and body); 503 ``render_timeout`` past the time
            limit; 503 ``helper_failed`` when the helper died or the task failed unexpectedly.
        starlette.requests.ClientDisconnect
            The client of `request` went away (the task is stopped).
        """
        from starlette.requests import ClientDisconnect

        limit = self.timeout_s if timeout_s is None else float(timeout_s)
        queue = self._queue()
        try:
            slot = await asyncio.wait_for(queue.get(), timeout=limit)
        except asyncio.TimeoutError:
            raise self._timeout_error(limit, waiting=True) from None
        stop = None
        try:
            if not slot.alive():
                slot.kill()
                try:
                    await to_thread.run_sync(slot.start)  # not counted: the process is not the task
                except ApiError:
                    raise
                except Exception:
                    log.exception("could not start a helper process")
                    slot.kill()
                    raise ApiError(503, "helper_failed", "could not start a helper process; the cause is in "
                                   "the server log", retry_after_s=5) from None
            deadline = time.monotonic() + limit
            slot.conn.send((task, args, kwargs))
            loop = asyncio.get_running_loop()
            ready = loop.create_future()
            fd = slot.conn.fileno()
            loop.add_reader(fd, lambda: ready.done() or ready.set_result(None))
            try:
                while not ready.done():
                    left = deadline - time.monotonic()
                    if left <= 0:
                        stop = "timeout"
                        break
                    await asyncio.wait([ready], timeout=min(_POLL_S, left))
                    if not ready.done() and request is not None and await request.is_disconnected():
                        stop = "disconnect"
                        break
            finally:
                loop.remove_reader(fd)
            if stop is None:
                try:
                    kind, payload, stats = slot.conn.recv()
                except (EOFError, OSError):
                    stop = "died"
        except (EOFError, OSError):  # a broken pipe included
            stop = "died"
        except BaseException:
            slot.kill()  # cancelled (the server stopping, say): the helper's state is unknown
            queue.put_nowait(slot)
            raise
        if stop is not None:
            if stop == "died" and slot.proc is not None:
                slot.proc.join(2)  # reap it, for its exit code
            code = None if slot.proc is None else slot.proc.exitcode
            slot.kill()
            queue.put_nowait(slot)
            if stop == "timeout":
                self.timeouts += 1
                log.warning("helper task %s stopped after %.0f s (RECON_RENDER_TIMEOUT_S)", task, limit)
                raise self._timeout_error(limit)
            if stop == "disconnect":
                log.info("helper task %s stopped: its client disconnected", task)
                raise ClientDisconnect()
            raise ApiError(503, "helper_failed", f"the helper process running {task} died (exit code {code}); "
                           "it has been replaced, try again", retry_after_s=1)
        queue.put_nowait(slot)
        self.stats[stats.get("pid", 0)] = stats
        if kind == "ok":
            return payload
        if kind == "api":
            status, error, detail, extra = payload
            raise ApiError(status, error, detail, **extra)
        raise ApiError(503, "helper_failed", f"{task} failed unexpectedly; the error is in the server log")

    @staticmethod
    def _timeout_error(limit: float, waiting: bool = False) -> ApiError:
        what = "waited for a free render process" if waiting else "ran"
        return ApiError(503, "render_timeout", f"the request {what} longer than the limit "
                        f"RECON_RENDER_TIMEOUT_S={limit:g} s and was stopped", limit="RECON_RENDER_TIMEOUT_S",
                        limit_value=limit, headers={"Retry-After": "5"})
