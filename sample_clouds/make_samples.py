"""Remake every sample cloud of this folder: NAME.ply (binary), NAME.xyz (positions only) and NAME.json.

Each cloud is made by `recon sample` (reconstruction.cli.main), so the
``command`` in its JSON sidecar, run inside this folder, remakes NAME.ply bit
for bit. Run from the repository root::

    .venv/bin/python sample_clouds/make_samples.py            # all of them
    .venv/bin/python sample_clouds/make_samples.py torus ...  # some of them
"""
from __future__ import annotations

import json
import os
import sys
import time
from typing import NamedTuple

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from reconstruction.cli import main as recon  # noqa: E402
from reconstruction.io import read_cloud, write_cloud  # noqa: E402


class Sample(NamedTuple):
    name: str
    description: str
    argv: list  # `recon sample` arguments after the subcommand, without -o / --sidecar


SAMPLES = [
    Sample("sphere_noisy", "unit sphere, 20k points, Gaussian noise 0.005 along the normal",
           ["sphere", "--points", "20000", "--noise", "0.005", "--seed", "1"]),
    Sample("torus", "ring torus R = 1, r = 0.35, 20k points, noise 0.003",
           ["torus", "--points", "20000", "--noise", "0.003", "--seed", "2"]),
    Sample("cube_minus_sphere", "CSG cube minus sphere, sharp edges and circular creases, 25k noise-free points",
           ["cube_minus_sphere", "--points", "25000", "--noise", "0.0", "--seed", "3", "--resolution", "160"]),
    Sample("metaball_blob", "blob of four Wyvill metaballs, 20k points, noise 0.003",
           ["metaball_blob", "--points", "20000", "--noise", "0.003", "--seed", "4"]),
    Sample("superellipsoid", "superellipsoid (rounded box, exponents 4, 4, 3), 20k points, noise 0.002",
           ["superellipsoid", "--points", "20000", "--noise", "0.002", "--seed", "5"]),
    Sample("thin_plate", "closed disc plate of thickness 0.045 = 2.5 x point spacing, 20k noise-free points",
           ["thin_plate", "--points", "20000", "--noise", "0.0", "--seed", "6", "--resolution", "256",
            "--param", "thickness=0.045"]),
    Sample("close_spheres", "concentric spheres r = 1 and 0.907 (gap 0.093 = 3 x point spacing), 24k noise-free "
           "points", ["close_spheres", "--points", "24000", "--noise", "0.0", "--seed", "7", "--resolution", "160",
                      "--param", "gap=0.093"]),
    Sample("ellipsoid_density", "ellipsoid 1 x 0.7 x 0.5 with density rising 10x from -x to +x, 20k points, "
           "noise 0.002", ["ellipsoid", "--points", "20000", "--noise", "0.002", "--seed", "8",
                           "--density", "x:0.1"]),
    Sample("sphere_outliers", "unit sphere, 20k points, noise 0.005, 2% uniform outliers in the bounding box",
           ["sphere", "--points", "20000", "--noise", "0.005", "--seed", "9", "--outliers", "0.02"]),
    Sample("linked_tori_scan4", "two linked tori range-scanned from 4 viewpoints (occlusion holes), range noise "
           "0.002, 5% dropout, positions only", ["linked_tori", "--scan-views", "4", "--scan-width", "160",
                                                 "--scan-height", "160", "--elevation", "30", "--noise", "0.002",
                                                 "--dropout", "0.05", "--seed", "10", "--no-normals"]),
]


def _notes(side: dict) -> dict:
    """Ratios the thin-feature clouds are made for (checked by tests/test_sample_clouds.py)."""
    p, s = side["params"], side["spacing"]
    if side["shape"] == "thin_plate":
        return {"thickness_over_spacing": p["thickness"] / s}
    if side["shape"] == "close_spheres":
        return {"gap_over_spacing": p["gap"] / s}
    return {}


def make(sample: Sample, folder: str = HERE) -> dict:
    """Write NAME.ply, NAME.xyz and NAME.json for one sample; returns the sidecar."""
    ply = os.path.join(folder, sample.name + ".ply")
    js = os.path.join(folder, sample.name + ".json")
    xyz = os.path.join(folder, sample.name + ".xyz")
    code = recon(["sample", *sample.argv, "-o", ply, "--sidecar", js])
    if code != 0:
        raise SystemExit(f"recon sample failed for {sample.name} (exit {code})")
    with open(js, encoding="utf-8") as fh:
        side = json.load(fh)
    cloud = read_cloud(ply)
    write_cloud(cloud.replace(normals=None), xyz, format="xyz")
    side = {"name": sample.name, "description": sample.description, **side, **_notes(side),
            "files": {"ply": os.path.basename(ply), "xyz": os.path.basename(xyz)},
            "remake": f"cd sample_clouds && recon {' '.join(side['command'][1:])}"}
    with open(js, "w", encoding="utf-8") as fh:
        json.dump(side, fh, indent=1)
        fh.write("\n")
    return side


def main(names=None) -> int:
    todo = [s for s in SAMPLES if not names or s.name in names]
    unknown = set(names or ()) - {s.name for s in SAMPLES}
    if unknown:
        print(f"unknown sample(s) {sorted(unknown)}; known: {', '.join(s.name for s in SAMPLES)}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    for s in todo:
        t = time.perf_counter()
        make(s)
        print(f"  {time.perf_counter() - t:5.1f} s  {s.name}")
    print(f"{len(todo)} clouds in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
