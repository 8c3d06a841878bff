"""Compile every numba kernel into the on-disk cache once, at set-up, so no user run compiles.

A cold cache costs minutes on two cores (a 1,500-point reconstruction: 121 s, of which
graph 23 s and normals 43 s, against 1.0 s warm), and a first service job or test that
pays it times out. The set-up (``scripts/bootstrap.sh``, the Dockerfile) therefore runs
`warm_up` (``recon warmup``) before it reports ready.

Numba compiles a kernel per argument *type* (dtype, dimensions, layout, read-only), so the
warm-up does not call kernels with made-up arguments: it runs the real code paths on small
inputs that take every branch a user's run can take (every graph, kernel, distance and
bandwidth mode; clean, noisy and decimated clouds; normals, colours and viewpoints from
the file; every field, render, polygonize, scan, metric and file format). Small inputs
give the same types as large ones.

Two processes share the work on two cores. Numba's cache index is rewritten without a
lock, so two processes that compile *different signatures of one kernel* at the same time
can lose one entry: the parallel phase therefore pairs two task groups that touch disjoint
kernels (the surface pipeline; fields, scanner, files and metrics), and every other task
runs after them, in one process. A last pass in a fresh process runs every task again and
counts what it still had to compile (0 when the cache is complete; anything it finds is
compiled then, so the cache is complete after it either way); it is skipped when the
parallel phase compiled nothing (all loaded: no entry can have been lost).

A stamp file in the cache folder records a finished warm-up for this exact code (the
sources that define kernels, numba, llvmlite, Python, CPU); `is_warm` reads it, so a
second set-up or a test session start costs milliseconds.
"""
from __future__ import annotations

import hashlib
import json
import platform
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple

from .kernel_cache import cache_dir, kernel_sources

__all__ = ["warm_up", "is_warm", "stamp_path", "fingerprint", "WarmupReport", "TASKS", "compiled_during"]

_PACKAGE = Path(__file__).resolve().parent


# ------------------------------------------------------------------------ what is compiled

class _CompileRecorder:
    """Collects the library kernels numba compiles (not loads from the cache) while installed."""

    def __init__(self, prefix: str = "reconstruction."):
        self.prefix = prefix
        self.names: list[str] = []

    def __enter__(self):
        from numba.core import event

        recorder = self

        class _Listener(event.Listener):
            def on_start(self, ev):
                pass

            def on_end(self, ev):
                f = ev.data["dispatcher"].py_func
                if f.__module__.startswith(recorder.prefix):
                    recorder.names.append(f"{f.__module__}.{f.__qualname__}")

        self._listener = _Listener()
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc):
        from numba.core import event

        event.unregister("numba:compile", self._listener)
        return False


def compiled_during(fn: Callable[[], object], *, prefix: str = "reconstruction.") -> list[str]:
    """Run `fn` and return the kernels of modules named `prefix`... that numba had to compile
    meanwhile, not load from memory or the cache (sorted, one entry per signature)."""
    with _CompileRecorder(prefix) as rec:
        fn()
    return sorted(rec.names)


# ------------------------------------------------------------------------ the tasks

def _sphere_cloud(n: int, noise: float, *, seed: int = 0, normals: bool = False, colors: bool = False):
    import numpy as np

    from .cloud import PointCloud

    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    nrm = p.copy()
    p = p + rng.normal(scale=noise, size=p.shape) if noise else p
    col = rng.integers(0, 256, size=(n, 3), dtype=np.uint8) if colors else None
    return PointCloud(p, nrm if normals else None, col)


def _reconstruct(cloud, **kw):
    from .pipeline import reconstruct

    kw.setdefault("resolution", 32)
    return reconstruct(cloud, **kw)


def _task_surface_default():
    """The default reconstruction of a clean cloud: graph, normals, support, MLS fit, meshing."""
    _reconstruct(_sphere_cloud(2500, 0.0))


def _task_fields_files_metrics():
    """Every analytic field (value, gradient, ray cast), the scanner, the file formats, the metrics."""
    import io

    import numpy as np

    from . import io as rio
    from .cloud import PointCloud
    from .mesh_distance import closest_point_on_triangles, point_mesh_distance
    from .metrics import evaluate
    from .polygonize import marching_cubes
    from .raycast import Camera, render
    from .scanner import orbit_viewpoints, sample_surface, scan
    from .shapes import SHAPES, get_shape

    from .fields.metaballs import POTENTIALS, Metaballs
    from .mls import kernel_weight
    from .params import KERNELS

    x = np.random.default_rng(0).uniform(-1.2, 1.2, size=(200, 3))
    fields = [get_shape(name) for name in SHAPES]
    # Infinite-support potentials sum densely, the others through a KD-tree; a segment skeleton.
    two = [[0.0, 0.0, 0.0], [0.6, 0.0, 0.0]]
    fields += [Metaballs(two, [1.0, 1.0], 0.3, potential=pot) for pot in POTENTIALS]
    fields.append(Metaballs(two, [1.0, 1.0], 0.3, potential="wyvill", segments=[[[-0.5, 0.0, 0.0], [0.5, 0.2, 0.0]]]))
    for f in fields:
        f.value(x)
        f.gradient(x)
        render(f, Camera.orbit(f.bounds, width=24, height=18))
    for kernel in KERNELS:
        kernel_weight(np.linspace(0.0, 1.2, 7), 1.0, kernel=kernel)
    closest_point_on_triangles(x, x[::-1], np.roll(x, 1, axis=0), np.roll(x, 2, axis=0))
    sphere = get_shape("sphere")
    cloud = sample_surface(sphere, 400, noise=0.01, outliers=0.02, rng=0)
    scan(get_shape("torus"), orbit_viewpoints(sphere.bounds, 2), width=24, height=24, noise=0.001, rng=0)
    mesh = marching_cubes(sphere, resolution=24)
    evaluate(mesh, sphere, n_samples=2000)
    evaluate(mesh, cloud, n_samples=2000)
    point_mesh_distance(cloud.points, mesh)
    # Files: every reader (text scanner, PLY list walker, PCD's LZF decoder) on the bytes a
    # client sends.
    c = PointCloud(cloud.points, cloud.points, np.full((len(cloud), 3), 7, np.uint8))
    for fmt, binary in (("ply", True), ("ply", False), ("xyz", True)):
        rio.read_cloud(rio.cloud_bytes(c, fmt, binary=binary), format=fmt)
    rio.read_cloud(b"1 2 3\n4 5 6\n7 8 10\n", format="xyz", min_points=1)
    rio.read_cloud(b"1,2,3\n4,5,6\n7,8,10\n", format="pts", min_points=1)
    rio.read_cloud(_ply_with_lists(), format="ply", min_points=1)
    rio.read_cloud(_pcd_compressed(cloud.points), format="pcd", min_points=1)
    for fmt in rio.MESH_FORMATS:
        buf = io.BytesIO(rio.mesh_bytes(mesh, fmt))
        rio.read_mesh(buf, format=fmt)


def _ply_with_lists() -> bytes:
    """A binary PLY whose second element has lists of two lengths (the row walker's case)."""
    import numpy as np

    head = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
            b"property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n")
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], "<f4").tobytes()
    f = bytes([3]) + np.array([0, 1, 2], "<i4").tobytes() + bytes([4]) + np.array([0, 1, 2, 3], "<i4").tobytes()
    return head + v + f


def _pcd_compressed(points) -> bytes:
    """A binary_compressed PCD of `points` (LZF literal runs only: a valid stream)."""
    import numpy as np

    n = points.shape[0]
    raw = b"".join(np.ascontiguousarray(points[:, a], "<f4").tobytes() for a in range(3))
    lzf = b"".join(bytes([len(raw[i:i + 32]) - 1]) + raw[i:i + 32] for i in range(0, len(raw), 32))
    head = (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n").encode()
    return head + np.array([len(lzf), len(raw)], "<u4").tobytes() + lzf


def _task_surface_noisy():
    """A noisy cloud: strided PCA, per-point noise, decimation into column means, weights."""
    _reconstruct(_sphere_cloud(6000, 0.03, seed=1))
    _reconstruct(_sphere_cloud(6000, 0.03, seed=1), noise_decimation=False, outlier_filter=False)


def _task_surface_options():
    """Every graph, kernel, distance and bandwidth mode; normals, colours and viewpoints given."""
    import numpy as np

    from .cloud import PointCloud
    from .scanner import orbit_viewpoints, scan
    from .shapes import get_shape

    small = _sphere_cloud(1500, 0.0, seed=2)
    _reconstruct(small, graph="knn", kernel="gauss", bandwidth=0.15)
    _reconstruct(small, graph="delaunay", kernel="cubic", distance="euclidean")
    _reconstruct(small, graph="ksig", k=6, kernel="tricube", bandwidth=0.2, distance="euclidean")
    _reconstruct(small, per_point_noise=False, curvature_support=False, local_gap_cap=False, min_fragment=0.0)
    _reconstruct(_sphere_cloud(1500, 0.0, seed=3, normals=True, colors=True))
    from .scanner import sample_surface

    torus = get_shape("torus")
    views = scan(torus, orbit_viewpoints(torus.bounds, 3), width=48, height=48, noise=0.002, rng=0)
    _reconstruct(PointCloud(views.points, None, None, views.viewpoints))
    # Two close sheets read as noisy, with nothing left to average (decimation declines).
    _reconstruct(sample_surface(get_shape("close_spheres"), 4000, rng=0), resolution=48)
    # A ball in the cavity of a ball: the outward rule's winding-number test between components.
    _reconstruct(PointCloud(np.vstack([_sphere_cloud(m, 0.0, seed=5 + m).points * r
                                       for m, r in ((1500, 1.0), (1000, 0.8), (500, 0.5))])))


def _task_implicit_render():
    """The MLS surface as a Field: values, gradients, ray casting (`recon render cloud`), a band."""
    import numpy as np

    from .pipeline import build_field
    from .polygonize import marching_cubes
    from .raycast import Camera, render

    f = build_field(_sphere_cloud(2500, 0.0, seed=4))
    f.value(np.zeros((5, 3)))
    f.gradient(np.full((5, 3), 0.5))
    render(f, Camera.orbit(f.bounds, width=40, height=30))
    marching_cubes(f, resolution=24)


class _Task(NamedTuple):
    name: str
    run: Callable[[], None]


#: (phase 1: two disjoint groups in parallel) then the rest, in this order.
TASKS: tuple[_Task, ...] = (
    _Task("surface: default reconstruction", _task_surface_default),
    _Task("fields, scanner, files, metrics", _task_fields_files_metrics),
    _Task("surface: noisy and decimated clouds", _task_surface_noisy),
    _Task("surface: graphs, kernels, distances, bandwidths", _task_surface_options),
    _Task("implicit surface: render and polygonize", _task_implicit_render),
)
_PARALLEL = 2  # the first tasks, run side by side


def _run_task(i: int) -> tuple[str, float, list[str]]:
    task = TASKS[i]
    t0 = time.perf_counter()
    names = compiled_during(task.run)
    return task.name, time.perf_counter() - t0, names


def _run_tasks(indices) -> list[tuple[str, float, list[str]]]:
    return [_run_task(i) for i in indices]


# ------------------------------------------------------------------------ stamp

def fingerprint() -> str:
    """Hash of what the compiled kernels depend on: the sources that define kernels (content
    and folder), numba, llvmlite, Python and the CPU.

    Other modules only choose the argument types; an edit there that brings a new type is
    compiled on first use, and the test summary (tests/conftest.py) names it."""
    import llvmlite
    import llvmlite.binding as llvm
    import numba

    h = hashlib.sha256()
    for part in (numba.__version__, llvmlite.__version__, sys.version, platform.machine(),
                 llvm.get_host_cpu_name(), str(_PACKAGE)):
        h.update(part.encode() + b"\0")
    for path in sorted({*kernel_sources(), Path(__file__).resolve()}):  # this file: the tasks
        h.update(str(path.relative_to(_PACKAGE)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:24]


def stamp_path() -> Path:
    """The stamp file of a finished warm-up of this code, in the cache folder."""
    return cache_dir() / "recon-warmup" / f"{fingerprint()}.json"


def is_warm() -> bool:
    """True when `warm_up` has finished for exactly this code, numba and CPU."""
    return stamp_path().is_file()


class WarmupReport(NamedTuple):
    """What `warm_up` did: skipped (already warm), seconds, per task (name, seconds, kernels
    compiled) and the kernels the final check still had to compile (normally none)."""

    skipped: bool
    seconds: float
    tasks: list
    missed: list
    cache_dir: Path


def warm_up(*, jobs: int = 2, force: bool = False, log: Callable[[str], None] | None = None) -> WarmupReport:
    """Compile every kernel into the cache (see the module docstring); idempotent.

    Parameters
    ----------
    jobs : int, default 2
        Processes for the first phase (1 runs every task in one process).
    force : bool, default False
        Run even when the stamp says the cache is warm.
    log : callable(str) or None
        Told about each task as it ends.

    Returns
    -------
    WarmupReport
    """
    log = log or (lambda s: None)
    where = cache_dir()
    if not force and is_warm():
        return WarmupReport(True, 0.0, [], [], where)
    t0 = time.perf_counter()
    # spawn: fresh interpreters (no inherited threads or numba state), the cache folder
    # reaches them through the environment (kernel_cache.configure set it).
    # Imported here: `recon --help` and every other subcommand build this parser (tens of ms).
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("spawn")
    done = []

    def report(results):
        for name, sec, names in results:
            done.append((name, sec, names))
            log(f"warm-up: {name}: {sec:.1f} s, {len(names)} kernels compiled")

    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=ctx) as pool:
        if jobs > 1:
            first = [pool.submit(_run_tasks, [i]) for i in range(_PARALLEL)]
            for fut in first:
                report(fut.result())
            rest = range(_PARALLEL, len(TASKS))
        else:
            rest = range(len(TASKS))
        report(pool.submit(_run_tasks, list(rest)).result())
    missed: list[str] = []
    if jobs > 1 and any(names for _, _, names in done[:_PARALLEL]):
        # Only the parallel phase can lose an index entry (see the module docstring).
        with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            check = pool.submit(_run_tasks, list(range(len(TASKS)))).result()
        missed = sorted({n for _, _, names in check for n in names})
        log(f"warm-up: check in a fresh process: {len(missed)} kernels still compiled"
            + (f" ({', '.join(missed)})" if missed else ""))
    seconds = time.perf_counter() - t0
    stamp = stamp_path()
    stamp.parent.mkdir(parents=True, exist_ok=True)
    tmp = stamp.with_suffix(".tmp")
    tmp.write_text(json.dumps({"seconds": round(seconds, 1), "missed_in_check": missed,
                               "tasks": [[n, round(s, 1), len(k)] for n, s, k in done]}, indent=1))
    tmp.replace(stamp)
    return WarmupReport(False, seconds, done, missed, where)


def add_arguments(parser) -> None:
    """The options of ``recon warmup`` (and ``python -m reconstruction.warmup``)."""
    parser.add_argument("--jobs", type=int, default=2, help="processes for the parallel phase (default: 2)")
    parser.add_argument("--force", action="store_true", help="run even if the cache is already warm")
    parser.add_argument("--quiet", action="store_true", help="print nothing when the cache is already warm")


def main(argv=None) -> int:
    """``python -m reconstruction.warmup [--force] [--jobs N]``, the same as ``recon warmup``."""
    import argparse

    p = argparse.ArgumentParser(prog="recon warmup", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run_cli(p.parse_args(argv))


def run_cli(args) -> int:
    """Run the warm-up unless the cache is warm, telling the user on stderr."""
    if not args.force and is_warm():
        if args.quiet:
            return 0
        print(f"recon warmup: kernels already compiled for this code ({cache_dir()})", file=sys.stderr)
        return 0
    print(f"recon warmup: compiling the numba kernels into {cache_dir()} (about 3 minutes on 2 cores, once)",
          file=sys.stderr, flush=True)
    rep = warm_up(jobs=args.jobs, force=True, log=lambda s: print(s, file=sys.stderr, flush=True))  # checked above
    print(f"recon warmup: done in {rep.seconds:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
