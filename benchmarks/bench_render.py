"""Timings of the ray caster (torus, 3-level CSG tree) and of marching cubes (sphere, dense vs narrow band).

Run from the repository root::

    .venv/bin/python benchmarks/bench_render.py [--repeat 3] [--out DIR]

Each figure is the best of `--repeat` runs after one warm-up (numba compilation
and imports excluded). Targets on the 2-core development machine: each
640x480 render < 1 s. With `--out`, the shaded renders are written as PNGs.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from reconstruction.fields.base import AABB
from reconstruction.fields.csg import Difference, Intersection, Union
from reconstruction.fields.quadrics import Quadric, sphere
from reconstruction.fields.torus import Torus
from reconstruction.polygonize import Band, marching_cubes
from reconstruction.raycast import Camera, render, write_png


def csg_tree():
    """(sphere ∩ cube) − (three axis cylinders): a Difference of an Intersection and a Union of quadrics.

    The cube is the intersection of three slabs |x| < 1, |y| < 1, |z| < 1
    (degenerate quadrics x^2 - 1 < 0).
    """
    box = AABB(np.full(3, -1.5), np.full(3, 1.5))
    slabs = [Quadric(np.diag([*(np.eye(3)[k]), -1.0]), bounds=box) for k in range(3)]
    cylinders = [Quadric(np.diag([*(1.0 - np.eye(3)[k]), -0.5 ** 2]), bounds=box) for k in range(3)]
    return Difference(Intersection(sphere(1.3), *slabs), Union(*cylinders))


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly uniform points on the unit sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def best_of(fn, repeat: int):
    fn()  # warm-up: imports, numba compilation
    times = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None, help="folder for the shaded PNGs")
    args = ap.parse_args()
    print(f"cores: {os.cpu_count()}")

    rows = []
    for name, field in [("torus R=1 r=0.35", Torus(1.0, 0.35)), ("CSG (sphere ∩ cube) − 3 cylinders", csg_tree())]:
        cam = Camera.orbit(field.bounds, width=640, height=480)
        dt, r = best_of(lambda: render(field, cam), args.repeat)
        rows.append((f"render 640x480 {name}", dt, f"{int(np.isfinite(r.depth).sum())} hit pixels"))
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            write_png(r, os.path.join(args.out, name.split()[0].lower() + ".png"))

    ball = sphere(1.0)
    res = 256
    dt, m = best_of(lambda: marching_cubes(ball, resolution=res), args.repeat)
    b = m.metadata["bricks"]
    rows.append((f"marching_cubes sphere res {res}, dense", dt,
                 f"{len(m.faces)} faces, {b['evaluated']}/{b['total']} bricks, {b['nodes_evaluated']} evaluations"))
    h = m.metadata["grid"]["spacing"]
    pts = fibonacci_sphere(50_000)
    band = Band(pts, 3.0 * h)
    dt, mb = best_of(lambda: marching_cubes(ball, resolution=res, band=band), args.repeat)
    b = mb.metadata["bricks"]
    rows.append((f"marching_cubes sphere res {res}, band 3 voxels", dt,
                 f"{len(mb.faces)} faces, {b['evaluated']}/{b['total']} bricks, {b['nodes_evaluated']} evaluations, "
                 f"watertight={mb.is_watertight}"))

    width = max(len(r[0]) for r in rows)
    for label, dt, note in rows:
        print(f"{label:<{width}}  {dt * 1000:8.1f} ms  {note}")


if __name__ == "__main__":
    main()
