"""Benchmark helpers: wall-clock timing, peak resident memory (this process and one child), markdown tables."""
from __future__ import annotations

import contextlib
import os
import platform
import resource
import signal
import subprocess
import sys
import tempfile
import time
from typing import NamedTuple

__all__ = ["peak_rss_mb", "children_peak_rss_mb", "vm_hwm_mb", "timed", "ChildResult", "run_child",
           "markdown_table", "machine_summary"]

# ru_maxrss is in KiB on Linux and in bytes on macOS.
_RSS_UNIT = 1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0


def vm_hwm_mb(pid: int | str = "self") -> float | None:
    """Peak RSS (``VmHWM`` of ``/proc/PID/status``) of a live process, MiB; None where /proc has no such line.

    Unlike ``ru_maxrss`` it belongs to the process's own address space only.
    Linux hands a child the high-water mark of the address space it was
    forked (or vforked) from when it execs: ``ru_maxrss`` of a fresh child,
    from ``wait4``, ``RUSAGE_CHILDREN`` or its own ``RUSAGE_SELF``, is at least
    the parent's RSS at spawn time (a parent at 500 MB spawning ``python -c
    pass``: wait4 says 504 MB, VmHWM 11 MB).
    """
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MiB: VmHWM where /proc has it, else ``ru_maxrss``."""
    hwm = vm_hwm_mb()
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / _RSS_UNIT


def children_peak_rss_mb() -> float:
    """Largest ``ru_maxrss`` among all waited-for children so far, MiB (``RUSAGE_CHILDREN``).

    A maximum over *every* child, never reset, and inflated by the parent's
    own RSS at spawn time (see `vm_hwm_mb`): use `run_child` for per-method figures.
    """
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / _RSS_UNIT


@contextlib.contextmanager
def timed(timings: dict, name: str):
    """Add the wall-clock seconds of the ``with`` body to ``timings[name]`` (``time.perf_counter``)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0


class ChildResult(NamedTuple):
    """One finished child process: exit code (negative: killed by that signal), wall seconds, peak RSS MiB.

    ``peak_rss_mb`` is the child's VmHWM as last polled (None without /proc);
    ``ru_maxrss_mb`` is wait4's figure, kept for reference (inflated, see `vm_hwm_mb`).
    """

    returncode: int
    seconds: float
    peak_rss_mb: float | None
    ru_maxrss_mb: float
    stdout: str
    stderr: str
    timed_out: bool


def run_child(argv: list[str], *, timeout: float | None = None, env: dict | None = None,
              cwd: str | None = None, poll: float = 0.02) -> ChildResult:
    """Run `argv` in a fresh process and measure it alone.

    The peak RSS is the child's VmHWM, polled every `poll` seconds from
    ``/proc/PID/status`` while it runs (a high-water mark, so only growth in
    the last interval before exit can be missed; a child that reports its own
    VmHWM at the end is exact). stdout/stderr go through temporary files (no
    pipe can fill up and block the child). On `timeout` seconds the child is
    killed (SIGKILL) and ``timed_out`` is True.
    """
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=out, stderr=err, env=env, cwd=cwd)
        timed_out = False
        hwm = None
        while True:
            now = vm_hwm_mb(proc.pid)  # read before wait4 reaps it: a zombie has no VmHWM
            if now is not None:
                hwm = now if hwm is None else max(hwm, now)
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid == proc.pid:
                break
            if timeout is not None and time.perf_counter() - t0 > timeout:
                os.kill(proc.pid, signal.SIGKILL)
                pid, status, usage = os.wait4(proc.pid, 0)
                timed_out = True
                break
            time.sleep(poll)
        seconds = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)  # Popen must not wait for it again
        out.seek(0)
        err.seek(0)
        return ChildResult(proc.returncode, seconds, hwm, usage.ru_maxrss / _RSS_UNIT, out.read(), err.read(),
                           timed_out)


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if v != v:
            return "–"
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def markdown_table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    """A GitHub markdown table of `rows` (dicts) with `columns` as (key, header) pairs; None shows as a dash."""
    head = "| " + " | ".join(h for _, h in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(_fmt(r.get(k)) for k, _ in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def machine_summary() -> str:
    """One line: CPU model, logical cores available to this process, Python and platform."""
    model = platform.processor() or ""
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{model or 'unknown CPU'}, {cores} cores available, Python {platform.python_version()}, {platform.system()}"
