"""Sharp creases against the peers: precision at the creases of a CSG part, and fins (issue 11 §3).

The cloud is ``sample_clouds/cube_minus_sphere.xyz`` (25k points of a unit cube minus a sphere of
radius 1.25, raw positions, noise-free): twelve 90 degree cube edges and six circular knife
rims where a face meets the spherical cavity at 37 degrees. With ``--scan``, the same part
range-scanned instead (`reconstruction.shapes.cube_minus_sphere_scan`: 8 views, 4 from 35 degrees above and 4 from below,
128 x 128 rays each, range noise 0.002: 48k points, written without the viewpoints), as a
machined part comes off a scanner. Every method gets positions only
(peers through ``peer_cli.py``, with their documented normal estimation; ours through
``recon reconstruct``) and its mesh is compared with the exact surface:

- F, precision, recall, Chamfer and Hausdorff from ``reconstruction.metrics.evaluate``
  (100k samples a side, tau = 0.5 % of the diagonal);
- **precision (exact)**: the share of 200k area samples of the mesh within tau of the truth;
- **crease precision**: the same for the samples within 4 tau of a crease line, and for those
  near the knife rims only;
- **fin area**: the share of the mesh's area near the creases that lies outside the solid and
  farther than tau from it (a sheet continued past a rim: a fin).

Distances for the crease figures are exact (`reconstruction.shapes.cube_minus_sphere_distance`):
the Newton projection onto a CSG surface does not converge at its creases, which is where these
figures look.

Run:  .venv/bin/python benchmarks/bench_creases.py --methods ours,bpa,poisson,apss,rimls
      .venv/bin/python benchmarks/bench_creases.py --scan --methods ours,bpa,poisson,apss,rimls
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from bench_cli import method_argv  # noqa: E402
from common import markdown_table, run_child  # noqa: E402

CLOUD = os.path.join(ROOT, "sample_clouds", "cube_minus_sphere.xyz")
METHODS = ("ours", "bpa", "poisson", "apss", "rimls", "spsr")


def run_method(method: str, src: str, out: str) -> None:
    res = run_child(method_argv(method, src, out), timeout=900)
    if res.returncode != 0:
        raise RuntimeError(f"{method} failed ({res.returncode}): {res.stderr[-500:]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--scan", action="store_true", help="the part range-scanned from 8 views (`shapes.cube_minus_sphere_scan`)")
    ap.add_argument("--out", default=None, help="results/creases (results/creases_scan with --scan)")
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = os.path.join(HERE, "results", "creases_scan" if args.scan else "creases")
    import trimesh

    from reconstruction.metrics import evaluate
    from reconstruction.shapes import cube_minus_sphere_crease_figures, cube_minus_sphere_scan, get_shape

    truth = get_shape("cube_minus_sphere", half=1.0, radius=1.25)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "cube_minus_sphere.ply")
        from reconstruction.io import read_cloud, write_cloud
        write_cloud(cube_minus_sphere_scan() if args.scan else read_cloud(CLOUD), src)
        for method in args.methods.split(","):
            out = os.path.join(tmp, f"{method}.ply")
            try:
                run_method(method, src, out)
            except RuntimeError as exc:
                rows.append({"method": method, "error": str(exc)[:200]})
                print(method, "failed:", exc, flush=True)
                continue
            mesh = trimesh.load(out, process=False)
            finite = np.isfinite(mesh.vertices).all(axis=1)
            if not finite.all():  # MeshLab's MLS marching cubes can leave NaN vertices: drop their faces
                mesh.update_faces(finite[mesh.faces].all(axis=1))
                mesh.remove_unreferenced_vertices()
                print(method, f"{int((~finite).sum())} non-finite vertices dropped", flush=True)
            m = evaluate(mesh, truth, n_samples=100_000)
            row = {"method": method, "faces": int(len(mesh.faces)), **{k: m[k] for k in (
                "f_score", "precision", "recall", "chamfer", "hausdorff")},
                **cube_minus_sphere_crease_figures(mesh, m["tau"])}
            rows.append(row)
            print(json.dumps(row), flush=True)
    cols = [("method", "method"), ("faces", "faces"), ("f_score", "F"), ("precision", "precision"),
            ("recall", "recall"), ("chamfer", "Chamfer"), ("hausdorff", "Hausdorff"),
            ("precision_exact", "precision (exact)"), ("crease_precision", "precision near creases"), ("knife_precision", "at the 37° rims"),
            ("fin_area", "fin area (near creases)")]
    title = ("a range scan of cube minus sphere (8 views, 48k points, range noise 0.002, positions only)"
             if args.scan else "cube minus sphere (25k points, positions only)")
    text = (f"# Sharp creases: {title}\n\n"
            f"Command: `.venv/bin/python benchmarks/bench_creases.py{' --scan' if args.scan else ''} --methods {args.methods}`\n\n"
            + markdown_table([r for r in rows if "error" not in r], cols) + "\n")
    for r in rows:
        if "error" in r:
            text += f"\n{r['method']}: {r['error']}\n"
    with open(args.out + ".md", "w") as fh:
        fh.write(text)
    with open(args.out + ".json", "w") as fh:
        json.dump(rows, fh, indent=1)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
