"""The command line a user of each peer library would write: point cloud in, mesh out, one process.

``benchmarks/bench_cli.py`` times whole runs of this program (interpreter start, the peer's
import, reading, normals, reconstruction, writing) against whole runs of `recon reconstruct`.
Each method imports only its own library (lazily, inside its function), so a process pays
only that library's start-up. The input is read as positions only: any normals in the file
are dropped, and every method estimates and orients its own.

Methods:

- ``poisson``: Open3D screened Poisson. Normals: ``estimate_normals(KDTreeSearchParamKNN(30))``
  and ``orient_normals_consistent_tangent_plane(30)`` (the settings of `benchmarks/poisson.py`);
  ``create_from_point_cloud_poisson(depth=8)`` (scale 1.1, all threads). **No density
  trimming**: the whole Poisson mesh is written, so on open scans it keeps the membranes it
  stretches over holes and beyond the data (they show as a lower precision). That is what a
  user who follows Open3D's basic call gets; `benchmarks/poisson.py` trims the 1 % lowest-density
  vertices for the in-process benchmarks instead.
- ``bpa``: Open3D ball pivoting, same normal estimation and orientation, radii 1, 2 and 4 x
  the mean nearest-neighbour distance (``compute_nearest_neighbor_distance``).
- ``apss``: PyMeshLab ``compute_normal_for_point_clouds`` (k = 10, smoothiter = 0, MeshLab's
  defaults), then ``generate_marching_cubes_apss`` (algebraic point set surface, resolution 200,
  other parameters MeshLab's defaults: filterscale 2, sphericalparameter 1).
- ``rimls``: same normals, then ``generate_marching_cubes_rimls`` (robust implicit MLS,
  resolution 200, MeshLab's defaults otherwise: filterscale 2, sigman 0.75).
- ``spsr``: same normals, then PyMeshLab's ``generate_surface_reconstruction_screened_poisson``
  (depth 8, MeshLab's defaults otherwise: no trimming either).

Meshes are written as binary PLY by the peer's own writer. Exit code 0 on success, 2 on a
usage error or a file the peer cannot read (one line on stderr), anything else is a crash.

Run:  .venv/bin/python benchmarks/peer_cli.py poisson sample_clouds/torus.ply /tmp/torus_poisson.ply
      .venv/bin/python benchmarks/peer_cli.py apss sample_clouds/torus.ply /tmp/torus_apss.ply
"""
from __future__ import annotations

import argparse
import os
import sys

#: Depth of both screened Poisson solvers (Open3D and MeshLab).
POISSON_DEPTH = 8
#: Neighbours of Open3D's PCA normals and of its tangent-plane orientation graph.
O3D_K_NORMALS = 30
O3D_K_ORIENT = 30
#: Ball radii of ball pivoting, in mean nearest-neighbour distances.
BPA_RADII = (1.0, 2.0, 4.0)
#: Neighbours of MeshLab's point-cloud normals (its default) and smoothing iterations.
MESHLAB_K_NORMALS = 10
MESHLAB_SMOOTHITER = 0
#: Marching-cubes grid of MeshLab's APSS and RIMLS (cells along the longest side).
MLS_RESOLUTION = 200


# ---------------------------------------------------------------- Open3D

def _o3d_cloud(path: str):
    """Positions of `path` as an Open3D cloud with estimated, consistently oriented normals."""
    import numpy as np
    import open3d as o3d

    read = o3d.io.read_point_cloud(path)
    pts = np.asarray(read.points)
    if pts.shape[0] < 4:
        raise ValueError(f"{path}: Open3D read {pts.shape[0]} points (unreadable or empty file)")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))  # positions only
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(O3D_K_NORMALS))
    pc.orient_normals_consistent_tangent_plane(O3D_K_ORIENT)
    return o3d, pc


def _o3d_write(o3d, mesh, out: str) -> int:
    if len(mesh.triangles) == 0:
        raise ValueError("the reconstruction has no triangles")
    if not o3d.io.write_triangle_mesh(out, mesh, write_ascii=False):
        raise OSError(f"{out}: Open3D could not write the mesh")
    return len(mesh.triangles)


def run_poisson(src: str, out: str) -> int:
    """Open3D screened Poisson depth 8, no density trimming."""
    o3d, pc = _o3d_cloud(src)
    mesh, _density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=POISSON_DEPTH)
    return _o3d_write(o3d, mesh, out)


def run_bpa(src: str, out: str) -> int:
    """Open3D ball pivoting, radii 1, 2, 4 x the mean nearest-neighbour distance."""
    import numpy as np

    o3d, pc = _o3d_cloud(src)
    nn = float(np.mean(pc.compute_nearest_neighbor_distance()))
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
        pc, o3d.utility.DoubleVector([r * nn for r in BPA_RADII]))
    return _o3d_write(o3d, mesh, out)


# ---------------------------------------------------------------- PyMeshLab

def _meshlab(src: str):
    """A MeshSet holding the positions of `src` with MeshLab's point-cloud normals."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    try:
        ms.load_new_mesh(src)
    except pymeshlab.PyMeshLabException as exc:
        raise ValueError(f"{src}: PyMeshLab cannot read it: {exc}") from exc
    m = ms.current_mesh()
    if m.vertex_number() < 4:
        raise ValueError(f"{src}: PyMeshLab read {m.vertex_number()} points")
    if m.face_number():  # a mesh given as input: keep its vertices only, like the other methods
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=m.vertex_matrix()))
    ms.compute_normal_for_point_clouds(k=MESHLAB_K_NORMALS, smoothiter=MESHLAB_SMOOTHITER)
    return ms


def _meshlab_write(ms, out: str) -> int:
    faces = ms.current_mesh().face_number()
    if faces == 0:
        raise ValueError("the reconstruction has no triangles")
    ms.save_current_mesh(out, binary=True)
    return faces


def run_apss(src: str, out: str) -> int:
    """MeshLab APSS marching cubes, resolution 200."""
    ms = _meshlab(src)
    ms.generate_marching_cubes_apss(resolution=MLS_RESOLUTION)  # adds the mesh as a new, current layer
    return _meshlab_write(ms, out)


def run_rimls(src: str, out: str) -> int:
    """MeshLab RIMLS marching cubes, resolution 200."""
    ms = _meshlab(src)
    ms.generate_marching_cubes_rimls(resolution=MLS_RESOLUTION)
    return _meshlab_write(ms, out)


def run_spsr(src: str, out: str) -> int:
    """MeshLab screened Poisson depth 8 (no trimming)."""
    ms = _meshlab(src)
    ms.generate_surface_reconstruction_screened_poisson(depth=POISSON_DEPTH)
    return _meshlab_write(ms, out)


METHODS = {"poisson": run_poisson, "bpa": run_bpa, "apss": run_apss, "rimls": run_rimls, "spsr": run_spsr}
#: Which library each method needs (bench_cli.py skips a method whose library does not import).
LIBRARY = {"poisson": "open3d", "bpa": "open3d", "apss": "pymeshlab", "rimls": "pymeshlab", "spsr": "pymeshlab"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="peer_cli.py", description=__doc__.splitlines()[0])
    ap.add_argument("method", choices=sorted(METHODS))
    ap.add_argument("cloud", help="input point cloud (PLY; positions are read, anything else ignored)")
    ap.add_argument("output", help="output mesh (PLY)")
    a = ap.parse_args(argv)
    if not os.path.isfile(a.cloud):
        print(f"peer_cli.py {a.method}: error: {a.cloud}: no such file", file=sys.stderr)
        return 2
    try:
        faces = METHODS[a.method](a.cloud, a.output)
    except (ValueError, OSError) as exc:
        print(f"peer_cli.py {a.method}: error: {exc}", file=sys.stderr)
        return 2
    print(f"{a.output}: {faces} faces ({a.method})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
