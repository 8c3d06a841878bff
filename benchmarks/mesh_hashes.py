"""The meshes `reconstruct` makes of every sample cloud, as sha256 of their vertex and face arrays.

A refactoring that must not change behaviour gives the same table before and after (compare
the two outputs); a change on purpose names the clouds whose hashes moved, and why, in its
commit. Parameter sets: the defaults and three non-default ones.

Run:  .venv/bin/python benchmarks/mesh_hashes.py [--out benchmarks/results/mesh_hashes.md]
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from reconstruction.io import read_cloud  # noqa: E402
from reconstruction.pipeline import reconstruct  # noqa: E402

PARAMS = {
    "defaults": {},
    "knn/gauss/res64": {"graph": "knn", "kernel": "gauss", "resolution": 64},
    "euclidean/bw0.1": {"distance": "euclidean", "bandwidth": 0.1, "resolution": 64},
    "no-filter/no-decim": {"outlier_filter": False, "noise_decimation": False, "resolution": 64},
}


def digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = ["| cloud | parameters | vertices sha256 | faces sha256 | faces |", "|---|---|---|---|---|"]
    for path in sorted((ROOT / "sample_clouds").glob("*.ply")):
        cloud = read_cloud(path)
        for name, kw in PARAMS.items():
            mesh = reconstruct(cloud, **kw).mesh
            rows.append(f"| {path.stem} | {name} | {digest(mesh.vertices)} | {digest(mesh.faces)} | {len(mesh.faces)} |")
            print(rows[-1], flush=True)
    if args.out:
        Path(args.out).write_text("\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
