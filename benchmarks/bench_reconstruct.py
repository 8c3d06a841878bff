"""Benchmark: our MLS reconstruction against Open3D Poisson (depth 8 and 9) on clouds with known ground truth.

Every method runs in a fresh subprocess on the same points *without normals*
(they are stripped: both sides must estimate them), so the peak RSS of one
method is that child's own high-water mark: VmHWM from /proc, reported by
the child at its end and polled by the parent (``ru_maxrss`` of a child, from
``wait4`` or ``RUSAGE_CHILDREN``, would include the parent's RSS at spawn
time on Linux; see `common.vm_hwm_mb`). It includes the interpreter and the
imports (numpy, numba and the library; Open3D), reported as ``rss_before_mb``
in the JSON. Ours runs
twice in its child and the second run is timed: the first pays numba's JIT
compilation (or cache load). The metrics are computed in the parent against
the exact surface (a Field from the cloud's JSON sidecar, or the generator's
shape), see `reconstruction.metrics`.

Usage (from the repository root)::

    python benchmarks/bench_reconstruct.py                      # sample_clouds/*.ply + sphere@100000 + scan@100000
    python benchmarks/bench_reconstruct.py --methods poisson8,poisson9 --clouds sphere@100000
    python benchmarks/bench_reconstruct.py --large              # adds scan@1000000

A generated cloud is ``NAME@N``: ``sphere`` is a unit sphere sampled with
plain numpy (uniform directions, Gaussian radial noise sigma = 0.005);
``scan`` is an 8-view range scan (4 from 35 degrees above, 4 from below) of
the default torus (R = 1, r = 0.35) by `reconstruction.scanner`, range noise
sigma = 0.001 of the bounding-box diagonal, subsampled to N.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# The sibling modules are imported by plain name from this folder: `import benchmarks.x` would find the
# unrelated top-level `benchmarks` package that dash installs into site-packages.
for _p in (HERE, ROOT):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from common import machine_summary, markdown_table, peak_rss_mb, run_child  # noqa: E402

#: "ours-nodecim" is ours with noise_decimation=False (every point fitted), for comparison.
METHODS = ("ours", "ours-nodecim", "poisson8", "poisson9")
COLUMNS = [("cloud", "cloud"), ("points", "points"), ("method", "method"), ("seconds", "seconds"),
           ("peak_rss_mb", "peak RSS MB"), ("chamfer", "Chamfer"), ("f_score", "F-score @0.5% diag"),
           ("hausdorff", "Hausdorff"), ("faces", "faces"), ("note", "note")]
SPHERE_NOISE = 0.005
SCAN_NOISE = 0.001  # of the bounding-box diagonal


# ------------------------------------------------------------------ clouds
def numpy_sphere(n: int, *, noise: float = SPHERE_NOISE, rng=0) -> np.ndarray:
    """`n` points on the unit sphere (uniform directions) with Gaussian radial noise `noise`; plain numpy."""
    g = np.random.default_rng(rng)
    d = g.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (1.0 + noise * g.normal(size=(n, 1)))


def _sphere_truth():
    try:
        from reconstruction.shapes import get_shape

        return get_shape("sphere", radius=1.0), "sphere(radius=1)"
    except ImportError:
        pass
    try:
        from reconstruction.fields.quadrics import sphere

        return sphere(1.0), "sphere(radius=1)"
    except ImportError:
        import trimesh

        return trimesh.creation.icosphere(subdivisions=7), "icosphere(7) mesh"


def scanned_torus(n: int, *, rng=0):
    """A multi-view noisy range scan of the default torus, subsampled to exactly `n` points; (points, field)."""
    from reconstruction.scanner import orbit_viewpoints, scan
    from reconstruction.shapes import get_shape

    field = get_shape("torus")
    # Four views from above and four from below (staggered): the whole torus is seen, with the
    # uneven density, grazing-angle thinning and inner-ring shadows of real scans.
    views = np.concatenate([orbit_viewpoints(field.bounds, 4, elevation=35.0),
                            orbit_viewpoints(field.bounds, 4, elevation=-35.0, azimuth0=45.0)])
    noise = SCAN_NOISE * field.bounds.diagonal
    probe = scan(field, views, width=32, height=32, rng=rng)
    hits_per_pixel = max(len(probe) / (8 * 32 * 32), 1e-3)
    side = int(np.ceil(np.sqrt(1.15 * n / (8 * hits_per_pixel))))
    cloud = scan(field, views, width=side, height=side, noise=noise, rng=rng)
    pts = cloud.points
    if pts.shape[0] < n:
        raise RuntimeError(f"scan gave {pts.shape[0]} points, fewer than the {n} asked for")
    pick = np.sort(np.random.default_rng(rng).choice(pts.shape[0], n, replace=False))
    return pts[pick], field


def _read_points(path: str) -> np.ndarray:
    try:
        from reconstruction.io import read_cloud

        return read_cloud(path).points
    except ImportError:
        import trimesh

        return np.asarray(trimesh.load(path, process=False).vertices, dtype=np.float64)


def _sidecar_truth(path: str):
    side = os.path.splitext(path)[0] + ".json"
    if not os.path.isfile(side):
        return None, "no sidecar"
    with open(side, encoding="utf-8") as fh:
        meta = json.load(fh)
    if "shape" not in meta:
        return None, "sidecar without 'shape'"
    from reconstruction.shapes import get_shape

    params = meta.get("params") or {}
    return get_shape(meta["shape"], **params), meta["shape"]


def load_cloud(spec: str, *, default_points: int):
    """(name, points, truth or None, truth description) for a file path or a generated ``NAME[@N]``."""
    if os.path.isfile(spec):
        truth, desc = _sidecar_truth(spec)
        return os.path.basename(spec), _read_points(spec), truth, desc
    name, _, count = spec.partition("@")
    n = int(count) if count else default_points
    if name == "sphere":
        truth, desc = _sphere_truth()
        return f"sphere@{n}", numpy_sphere(n), truth, desc
    if name == "scan":
        pts, field = scanned_torus(n)
        return f"scan-torus@{n}", pts, field, "torus"
    raise ValueError(f"cloud {spec!r} is neither a file nor one of sphere@N, scan@N")


# ------------------------------------------------------------------ worker (runs in the child)
def _worker(method: str, points_path: str, out_path: str, resolution) -> None:
    points = np.load(points_path)
    info: dict = {"rss_before_mb": None}
    if method in ("ours", "ours-nodecim"):
        from reconstruction.cloud import PointCloud
        from reconstruction.pipeline import reconstruct

        cloud = PointCloud(points)  # no normals: they are estimated
        kw = {} if resolution is None else {"resolution": resolution}
        if method == "ours-nodecim":
            kw["noise_decimation"] = False
        info["rss_before_mb"] = peak_rss_mb()
        t0 = time.perf_counter()
        reconstruct(cloud, **kw)
        info["warmup_seconds"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        rec = reconstruct(cloud, **kw)
        info["seconds"] = time.perf_counter() - t0
        mesh = rec.mesh
        info["timings"] = {k: float(v) for k, v in dict(rec.timings).items()}
        info["stats"] = {k: v for k, v in dict(rec.stats).items() if isinstance(v, (int, float, str, bool))}
    elif method.startswith("poisson"):
        import open3d  # noqa: F401  (imported before the baseline reading, like numba for ours)

        from poisson import poisson_reconstruct

        info["rss_before_mb"] = peak_rss_mb()
        mesh, timings = poisson_reconstruct(points, depth=int(method[len("poisson"):]))
        info["seconds"] = timings["total"]
        info["timings"] = timings
    else:
        raise ValueError(f"unknown method {method!r}")
    np.savez(out_path, vertices=np.asarray(mesh.vertices, dtype=np.float64),
             faces=np.asarray(mesh.faces, dtype=np.int64))
    info["peak_rss_self_mb"] = peak_rss_mb()  # VmHWM at the end: exact, covers both of our runs
    with open(out_path + ".json", "w", encoding="utf-8") as fh:
        json.dump(info, fh)


# ------------------------------------------------------------------ parent
def _ours_available() -> bool:
    try:
        return importlib.util.find_spec("reconstruction.pipeline") is not None
    except ImportError:
        return False


def run_method(method: str, points_path: str, workdir: str, *, resolution, timeout: float) -> dict:
    out = os.path.join(workdir, f"{method}.npz")
    argv = [sys.executable, os.path.abspath(__file__), "--worker", method, points_path, out,
            "auto" if resolution is None else str(resolution)]
    env = dict(os.environ)  # the child finds the same kernel cache (reconstruction.kernel_cache)
    res = run_child(argv, timeout=timeout, env=env, cwd=ROOT)
    row: dict = {"method": method, "peak_rss_mb": res.peak_rss_mb, "ru_maxrss_mb": res.ru_maxrss_mb,
                 "wall_seconds": res.seconds}
    if res.timed_out:
        row["note"] = f"timed out after {timeout:.0f} s"
        return row
    if res.returncode != 0:
        last = (res.stderr.strip().splitlines() or ["(no stderr)"])[-1]
        row["note"] = f"failed: {last[:160]}"
        return row
    with open(out + ".json", encoding="utf-8") as fh:
        info = json.load(fh)
    polled = row["peak_rss_mb"]
    row.update(info)
    row["peak_rss_mb"] = max(v for v in (polled, info.get("peak_rss_self_mb")) if v is not None)
    data = np.load(out)
    row["_vertices"], row["_faces"] = data["vertices"], data["faces"]
    row["faces"] = int(data["faces"].shape[0])
    if "warmup_seconds" in info:
        row["note"] = f"first run {info['warmup_seconds']:.1f} s (JIT)"
    return row


def score(row: dict, truth, *, n_samples: int) -> None:
    import trimesh

    from reconstruction.metrics import evaluate

    if truth is None or "_faces" not in row or row["faces"] == 0:
        return
    mesh = trimesh.Trimesh(row.pop("_vertices"), row.pop("_faces"), process=False)
    r = evaluate(mesh, truth, n_samples=n_samples, rng=0)
    row.update(chamfer=r["chamfer"], f_score=r["f_score"], hausdorff=r["hausdorff"], tau=r["tau"],
               normal_consistency=r["normal_consistency"], precision=r["precision"], recall=r["recall"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clouds", nargs="+", default=None,
                    help="PLY files (truth from the .json sidecar) and/or generated NAME@N (sphere, scan); "
                         "default: sample_clouds/*.ply, sphere@POINTS, scan@POINTS")
    ap.add_argument("--points", type=int, default=100_000, help="size of generated clouds (default 100000)")
    ap.add_argument("--large", action="store_true", help="also run scan@1000000")
    ap.add_argument("--resolution", default="auto", help="our marching-cubes resolution (default auto)")
    ap.add_argument("--methods", default="ours,poisson8,poisson9", help=f"comma list from {','.join(METHODS)}")
    ap.add_argument("--samples", type=int, default=100_000, help="metric samples per surface (default 100000)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per method run (default 1800)")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "reconstruct.md"),
                    help="markdown output (a .json with the raw rows is written next to it)")
    args = ap.parse_args(argv)

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            ap.error(f"--methods: unknown method {m!r}; choose from {', '.join(METHODS)}")
    resolution = None if args.resolution == "auto" else int(args.resolution)
    specs = args.clouds
    if specs is None:
        specs = sorted(glob.glob(os.path.join(ROOT, "sample_clouds", "*.ply")))
        specs += [f"sphere@{args.points}", f"scan@{args.points}"]
    if args.large:
        specs.append("scan@1000000")

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_reconstruct_") as work:
        for spec in specs:
            try:
                name, points, truth, desc = load_cloud(spec, default_points=args.points)
            except Exception as exc:  # a missing generator must not sink the other clouds
                rows.append({"cloud": spec, "method": "–", "note": f"cloud unavailable: {exc}"[:160]})
                print(f"# {spec}: unavailable ({exc})", file=sys.stderr)
                continue
            path = os.path.join(work, "points.npy")
            np.save(path, np.ascontiguousarray(points, dtype=np.float64))
            for m in methods:
                if m.startswith("ours") and not _ours_available():
                    rows.append({"cloud": name, "points": len(points), "method": m,
                                 "note": "skipped: reconstruction.pipeline not available"})
                    continue
                print(f"# {name} ({len(points)} points, truth {desc}): {m} ...", file=sys.stderr, flush=True)
                row = run_method(m, path, work, resolution=resolution, timeout=args.timeout)
                row.update(cloud=name, points=len(points), truth=desc)
                try:
                    score(row, truth, n_samples=args.samples)
                except Exception as exc:
                    row["note"] = (row.get("note", "") + f"; metrics failed: {exc}")[:200]
                row.pop("_vertices", None)
                row.pop("_faces", None)
                rows.append(row)
    table = markdown_table(rows, COLUMNS)
    head = (f"Reconstruction benchmark, {time.strftime('%Y-%m-%d %H:%M')}; {machine_summary()}.\n"
            f"Metrics against the exact surface with {args.samples} samples per surface; F-score at 0.5% of the "
            f"truth's bounding-box diagonal. Command: `python benchmarks/bench_reconstruct.py "
            f"{' '.join(argv if argv is not None else sys.argv[1:])}`\n\n")
    print(table)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as fh:
        fh.write(head + table + "\n")
    with open(os.path.splitext(args.out)[0] + ".json", "w", encoding="utf-8") as fh:
        json.dump(rows, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _, _, method, points_path, out_path, res = sys.argv
        _worker(method, points_path, out_path, None if res == "auto" else int(res))
        sys.exit(0)
    sys.exit(main())
