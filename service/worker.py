"""The worker process: runs one reconstruction and writes its progress and result back itself."""
from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
import traceback
from pathlib import Path

__all__ = ["run_job", "PRELOAD"]

#: Modules the forkserver imports once (service._preload imports the library, forgiving failures).
PRELOAD = ["service._preload"]

#: Niceness added to worker processes.
WORKER_NICE = 5

log = logging.getLogger("service.worker")


def _watch_parent() -> None:
    """Exit as soon as the server dies (kill -9 included): its pipe end closes, the sentinel fires."""
    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:  # pragma: no cover - always set for our start methods
        return

    def watch():
        from multiprocessing.connection import wait

        wait([parent.sentinel])
        os._exit(3)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


class _Progress:
    """The pipeline's progress(stage, fraction) callback: throttled row updates plus stage timings."""

    def __init__(self, handle, stages=(), min_interval_s: float = 0.1):
        self.handle = handle
        self.stages = tuple(stages)
        self.min_interval_s = min_interval_s
        self.stage = None
        self.stage_start = time.perf_counter()
        self.timings: dict[str, float] = {}
        self.last_write = 0.0
        self.fraction = 0.0

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.perf_counter()
        changed = stage != self.stage
        if changed and self.stage is not None:
            self.timings[self.stage] = self.timings.get(self.stage, 0.0) + now - self.stage_start
        if changed:
            self.stage, self.stage_start = stage, now
        self.fraction = min(1.0, max(self.fraction, self.overall(str(stage), fraction)))
        if changed or now - self.last_write >= self.min_interval_s:
            self.last_write = now
            if not self.handle.update(stage=str(stage), progress=self.fraction, timings=self.timings):
                os._exit(0)  # cancelled or taken over by a newer run: stop quietly

    def overall(self, stage: str, fraction) -> float:
        """Job progress in [0, 1] from the pipeline's (stage, fraction of that stage)."""
        if stage == "reading":
            return 0.0
        if stage == "writing":
            return 0.98
        try:
            f = min(1.0, max(0.0, float(fraction)))
        except (TypeError, ValueError):
            f = 0.0
        if f != f:
            f = 0.0
        if stage in self.stages:
            return 0.02 + 0.96 * (self.stages.index(stage) + f) / len(self.stages)
        return self.fraction

    def close(self) -> dict[str, float]:
        if self.stage is not None:
            self.timings[self.stage] = self.timings.get(self.stage, 0.0) + time.perf_counter() - self.stage_start
            self.stage = None
        return self.timings


#: The web page's point overlay holds at most this many points (a stride through the cloud).
OVERLAY_POINTS = 200_000


def _write_overlay(jd: Path, points) -> None:
    """``points.f32``: the cloud's points for the web page's overlay, raw little-endian float32
    x y z triples (at most OVERLAY_POINTS): the browser reads them without a parser, and the
    web process never parses a cloud."""
    import numpy as np

    from .files import atomic_write

    step = max(1, -(-len(points) // OVERLAY_POINTS))
    atomic_write(jd / "points.f32", np.ascontiguousarray(points[::step], dtype="<f4").tobytes())


def run_job(db_path: str, job_dir: str, job_id: str, token: str, max_resolution: int,
            numba_threads: int = 0, scheduler: str = "", local_points: int = 0) -> None:
    """Reconstruct job `job_id` (run `token`) from its stored cloud; store ``mesh.ply`` and the stats.

    With a Dask `scheduler`, a cloud of more than `local_points` points is reconstructed in
    tiles on that cluster (`reconstruction.tiles`), streamed from the upload when its header
    declares the count; cancelling the job ends this process, its Dask client with it, and
    the scheduler drops the client's tasks.

    Every write goes through the run's token: once the job is cancelled or re-queued by a
    restarted server, this process's writes are ignored and it exits.
    """
    _watch_parent()
    try:  # below the server's priority: status requests stay quick while every core reconstructs
        os.nice(WORKER_NICE)
    except OSError:  # pragma: no cover - not permitted here; run at the same priority
        pass
    from . import library
    from .files import atomic_write
    from .store import RunHandle

    handle = RunHandle(db_path, job_id, token)
    row = handle.row()
    if row is None or row.token != token:
        return
    if numba_threads > 0:
        try:
            import numba

            numba.set_num_threads(min(numba_threads, numba.config.NUMBA_NUM_THREADS))
        except Exception:  # pragma: no cover - numba is a dependency; a failure only costs speed
            pass
    progress = _Progress(handle)
    jd = Path(job_dir)
    try:
        progress.stages = library.stages()
        t0 = time.perf_counter()
        progress("reading", 0.0)
        upload = next(iter(sorted(jd.glob("cloud.*"))), None)
        if upload is None:
            raise FileNotFoundError(f"the upload of job {job_id} is missing from {jd}")
        declared = library.declared_points(upload, row.format) if scheduler else None
        if scheduler and declared is not None and declared > local_points:
            progress.stages = library.tiled_stages()
            t_read = time.perf_counter() - t0
            # The mesh is streamed into the job's directory tile by tile, never whole in this process.
            result = library.reconstruct_file(upload, jd / "mesh.part.ply", **dict(row.parameters),
                                              max_resolution=max_resolution, tiles=_tile_count(declared),
                                              scheduler=scheduler, progress=progress)
        else:
            cloud = library.read_cloud(upload, format=row.format)
            t_read = time.perf_counter() - t0
            _write_overlay(jd, cloud.points)
            tiled = bool(scheduler) and len(cloud) > local_points
            if tiled:
                progress.stages = library.tiled_stages()
            result = library.reconstruct(cloud, **dict(row.parameters), max_resolution=max_resolution,
                                         progress=progress, tiles=_tile_count(len(cloud)) if tiled else None,
                                         scheduler=scheduler or None)
        t1 = time.perf_counter()
        progress("writing", 0.99)
        streamed = getattr(result, "mesh_path", None)
        if streamed:
            os.replace(streamed, jd / "mesh.ply")
            n_bytes = (jd / "mesh.ply").stat().st_size
        else:
            mesh = result.mesh_data if hasattr(result, "mesh_data") else result.mesh  # no trimesh needed for a PLY
            data = library.mesh_bytes(mesh, "ply")
            atomic_write(jd / "mesh.ply", data)
            n_bytes = len(data)
        seen = progress.close()
        stages = {str(k): float(v) for k, v in dict(result.timings or {}).items() if k != "total"}
        if not stages:  # fall back on what the progress callback measured
            stages = {k: v for k, v in seen.items() if k not in ("reading", "writing")}
        timings = {"reading": t_read, **stages, "writing": time.perf_counter() - t1,
                   "total": time.perf_counter() - t0}
        stats = _jsonable(dict(result.stats or {}))
        if not streamed:
            stats.setdefault("vertices", int(len(mesh.vertices)))
            stats.setdefault("triangles", int(len(mesh.faces)))
        stats["mesh_bytes"] = n_bytes
        # Kept with the stats row, shown apart: the job's `warnings` (service.jobs.job_view).
        stats["warnings"] = [str(w) for w in getattr(result, "warnings", ())]
        handle.finish("succeeded", stage="done", progress=1.0, stats=stats, timings=timings)
    except BaseException as exc:  # the row must say why, whatever went wrong
        from reconstruction.errors import ReconstructionError

        from .errors import disk_full

        if disk_full(exc):
            message = "the server's disk was full; nothing was kept, submit the cloud again later"
            log.error("job %s: disk full: %s", job_id, exc)
        elif isinstance(exc, (ReconstructionError, ValueError)):
            message = f"{type(exc).__name__}: {exc}"
        else:
            message = f"internal error: {type(exc).__name__}: {exc}"
            log.error("job %s failed:\n%s", job_id, traceback.format_exc())
        handle.finish("failed", error=message, timings=progress.close())
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise


def _tile_count(n: int) -> int:
    """Tiles of about TILE_POINTS points (at least 2) for a cluster job of `n` points."""
    from reconstruction.tiles import TILE_POINTS

    return max(2, -(-int(n) // TILE_POINTS))


def _jsonable(d: dict) -> dict:
    import numpy as np

    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[str(k)] = _jsonable(v)
        elif isinstance(v, np.generic):
            out[str(k)] = v.item()
        elif isinstance(v, np.ndarray):
            out[str(k)] = v.tolist() if v.size <= 64 else f"array{v.shape}"
        elif isinstance(v, (str, int, float, bool, list, tuple)) or v is None:
            out[str(k)] = list(v) if isinstance(v, tuple) else v
        else:
            out[str(k)] = str(v)
    return out
