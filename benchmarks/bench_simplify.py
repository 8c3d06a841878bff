"""What `target_faces` costs: faces, PLY bytes and accuracy against the exact truth of each sample
cloud, at the full mesh and decimated to a half, a tenth and a fiftieth of its faces.

Run:  .venv/bin/python benchmarks/bench_simplify.py [--out benchmarks/results/simplify.md]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from reconstruction.io import mesh_bytes, read_cloud  # noqa: E402
from reconstruction.metrics import evaluate  # noqa: E402
from reconstruction.pipeline import reconstruct  # noqa: E402
from reconstruction.shapes import get_shape  # noqa: E402

CLOUDS = ("torus", "sphere_noisy", "cube_minus_sphere", "thin_plate", "close_spheres")
SHARES = (None, 0.5, 0.1, 0.02)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = ["| cloud | target | faces | watertight | PLY float32 (float64) | F-score | Chamfer | Hausdorff | "
            "simplify s |", "|---|---|---|---|---|---|---|---|---|"]
    for name in CLOUDS:
        side = json.loads((ROOT / "sample_clouds" / f"{name}.json").read_text())
        truth = get_shape(side["shape"], **side["params"])
        cloud = read_cloud(ROOT / "sample_clouds" / f"{name}.ply")
        full = None
        for share in SHARES:
            target = None if share is None else max(4, int(share * full))
            rec = reconstruct(cloud, target_faces=target)
            if share is None:
                full = len(rec.mesh.faces)
            m = evaluate(rec.mesh, truth, n_samples=100_000)
            t = rec.timings["postprocess"]
            size32, size64 = len(mesh_bytes(rec.mesh, "ply")), len(mesh_bytes(rec.mesh, "ply", precision="float64"))
            rows.append(f"| {name} | {'all' if share is None else f'{share:g} ({target})'} | {len(rec.mesh.faces)} | "
                        f"{rec.stats['watertight']} | {size32 / 1e6:.2f} MB ({size64 / 1e6:.2f}) | {m['f_score']:.4f} | "
                        f"{m['chamfer']:.5f} | {m['hausdorff']:.4f} | {t:.2f} |")
            print(rows[-1], flush=True)
    if args.out:
        Path(args.out).write_text(f"<!-- {time.strftime('%Y-%m-%d %H:%M')} -->\n" + "\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
