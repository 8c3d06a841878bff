"""Timings of value() and gradient() of every analytic primitive on 1M points, and of their ray queries.

Run from the repository root::

    .venv/bin/python benchmarks/bench_fields.py [--points 1000000] [--repeat 3]

Points are uniform in each primitive's bounds (fixed seed). Rays: a 640x480
pinhole camera at distance 4 looking at the primitive's centre (307,200 rays,
intersect and intervals). Each figure is the best of `--repeat` runs after a
warm-up (numba compilation excluded). Targets on the 2-core development
machine: value() of 1M points well under 0.2 s; the torus' 307k analytic ray
hits well under 1 s. The superquadrics use the generic sampling marcher, timed
on a 160x120 image (19,200 rays) since it costs ~ray_step^-1 evaluations a ray.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from reconstruction.fields import (Ratioquadric, Superellipsoid, Superhyperboloid, Supertoroid, Torus, cone, cylinder,
                                   ellipsoid, hyperboloid, paraboloid, sphere)

PRIMITIVES = [
    ("sphere", lambda: sphere(1.0), "analytic"),
    ("ellipsoid", lambda: ellipsoid((1.0, 0.7, 0.5)), "analytic"),
    ("cylinder", lambda: cylinder(0.7), "analytic"),
    ("cone", lambda: cone(0.7), "analytic"),
    ("paraboloid", lambda: paraboloid(), "analytic"),
    ("hyperboloid (1 sheet)", lambda: hyperboloid(sheets=1), "analytic"),
    ("torus", lambda: Torus(1.0, 0.3), "analytic"),
    ("superellipsoid p=(4,4,4)", lambda: Superellipsoid((1.0, 1.0, 1.0), (4.0, 4.0, 4.0)), "generic"),
    ("superellipsoid p=(.5,.5,.5)", lambda: Superellipsoid((1.0, 1.0, 1.0), (0.5, 0.5, 0.5)), "generic"),
    ("superhyperboloid", lambda: Superhyperboloid((1.0, 1.0, 1.0), (3.0, 3.0, 2.0)), "generic"),
    ("supertoroid", lambda: Supertoroid((1.0, 1.0, 1.0), (3.0, 3.0, 2.0), q=1 / 3, r=2.0, d=1.0, e=0.3), "generic"),
    ("ratioquadric p=(3,3,3)", lambda: Ratioquadric((1.0, 1.0, 1.0), (3.0, 3.0, 3.0)), "generic"),
]


def best(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def camera_rays(field, width: int, height: int):
    """Rays of a pinhole camera about 4.3 units from the bounds' centre, 45 degree horizontal field of view."""
    c = field.bounds.center
    eye = c + np.array([0.3, -4.0, 1.5])
    fwd = c - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    u, v = np.meshgrid(np.linspace(-1.0, 1.0, width), np.linspace(-1.0, 1.0, height) * height / width)
    s = np.tan(np.radians(22.5))
    d = fwd + s * (u.reshape(-1, 1) * right + v.reshape(-1, 1) * up)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape).copy(), d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"| {'primitive':28s} | value {args.points/1e6:g}M [s] | gradient [s] | rays | intersect [s] | "
          f"intervals [s] | hit % |")
    print("|" + "|".join(["-" * 30, "-" * 18, "-" * 14, "-" * 8, "-" * 15, "-" * 15, "-" * 7]) + "|")
    for name, make, kind in PRIMITIVES:
        f = make()
        b = f.bounds
        p = b.lo + rng.random((args.points, 3)) * b.size
        tv = best(lambda: f.value(p), args.repeat)
        tg = best(lambda: f.gradient(p), args.repeat)
        w, h = (640, 480) if kind == "analytic" else (160, 120)
        o, d = camera_rays(f, w, h)
        ti = best(lambda: f.intersect(o, d), args.repeat)
        tiv = best(lambda: f.intervals(o, d), args.repeat)
        hit = 100.0 * np.isfinite(f.intersect(o, d).t).mean()
        print(f"| {name:28s} | {tv:17.4f} | {tg:12.4f} | {w * h:6d} | {ti:13.4f} | {tiv:13.4f} | {hit:5.1f} |")


if __name__ == "__main__":
    main()
