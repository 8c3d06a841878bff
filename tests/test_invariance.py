"""What must not change the surface `reconstruct` builds: a net for reshaping the library.

A reconstruction is a function of the point *set* and its shape, not of the order the
points come in, the units they are written in or where they stand. The pipeline works in
a canonical frame (the cloud's bounding box scaled into the unit box, `preprocess`), so:

* a uniform scale maps onto the same canonical cloud up to rounding (exactly for a power
  of two), hence the same mesh, scaled;
* a quarter turn plus a power-of-two shift maps the bounding box, and with it the
  marching-cubes grid, onto itself: the same vertices up to rounding and, per cell, the
  same polygon (the marching-cubes table is not symmetric under the cube's rotations, so
  a quadrilateral may be split along its other diagonal);
* any other rotation turns the box, so the grid (and its spacing in input units) changes:
  the MLS *field* is still the same up to rounding, and the mesh differs only by where
  the new grid samples it (a small fraction of a cell; see the bounds below);
* a permutation of the points gives the identical mesh, array for array.

Bounds are measured on this code (torus 3,000 clean points, sphere 3,000 points with noise
0.01, resolution 48) and set with a margin; the measured values are in each test. The
last two tests hold the two order dependences this net found in `preprocess` (ties of the
Morton order, which duplicate is kept), fixed there.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from reconstruction.cloud import PointCloud
from reconstruction.pipeline import reconstruct
from reconstruction.scanner import sample_surface
from reconstruction.shapes import get_shape

# Every test here runs full reconstructions (about 1 s each, 2-6 per test).
pytestmark = pytest.mark.slow

RES = 48
#: Coordinates are rounded to multiples of 2**-QUANTUM_BITS, so that a shift by a power of
#: two up to 2**4 is exact in float64 (|x| < 2**5 needs 5 + 24 < 53 bits).
QUANTUM_BITS = 24
SHIFT = np.array([8.0, -16.0, 4.0])
CLOUDS = {"torus": ("torus", 0.0), "sphere_noisy": ("sphere", 0.01)}


@lru_cache(maxsize=None)
def points(name: str) -> np.ndarray:
    shape, noise = CLOUDS[name]
    p = sample_surface(get_shape(shape), 3000, noise=noise, rng=7).points
    out = np.round(p * 2.0 ** QUANTUM_BITS) / 2.0 ** QUANTUM_BITS
    out.setflags(write=False)
    return out


@lru_cache(maxsize=None)
def base(name: str):
    """The reconstruction of the cloud as it is (positions only: normals are estimated)."""
    return reconstruct(PointCloud(points(name).copy()), resolution=RES)


def cell(rec) -> float:
    """The marching-cubes cell of `rec` in input units."""
    return float(rec.mesh.metadata["grid"]["spacing"]) * rec.canonical.scale


def _segment_distance(p, a, b):
    ab = b - a
    t = np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    return np.linalg.norm(p - (a + np.clip(t, 0.0, 1.0)[:, None] * ab), axis=1)


def _point_triangle_distance(p, a, b, c):
    """Exact distance of p[i] to the triangle (a[i], b[i], c[i])."""
    n = np.cross(b - a, c - a)
    area2 = np.linalg.norm(n, axis=1)
    n = n / np.maximum(area2, 1e-300)[:, None]
    h = np.einsum("ij,ij->i", p - a, n)
    q = p - h[:, None] * n
    inside = area2 > 0
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= 0
    edges = np.minimum(np.minimum(_segment_distance(p, a, b), _segment_distance(p, b, c)),
                       _segment_distance(p, c, a))
    return np.where(inside, np.abs(h), edges)


def point_mesh_distance(pts: np.ndarray, mesh: trimesh.Trimesh, k: int = 8) -> np.ndarray:
    """Distance of each point to the triangles around its k nearest vertices of `mesh`: the
    exact distance to the mesh unless its nearest triangle has none of those vertices, and
    never less (an upper bound, so a bound on it is never met by luck)."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    _, near = cKDTree(v).query(pts, k=k)
    order = np.argsort(f.ravel(), kind="stable")
    start = np.searchsorted(f.ravel()[order], np.arange(len(v) + 1))
    face_of = order // 3  # faces around vertex j: face_of[start[j]:start[j + 1]]
    best = np.full(len(pts), np.inf)
    for j in range(k):
        vi = near[:, j]
        count = start[vi + 1] - start[vi]
        for s in range(int(count.max())):
            idx = np.flatnonzero(s < count)
            tri = v[f[face_of[start[vi[idx]] + s]]]
            best[idx] = np.minimum(best[idx], _point_triangle_distance(pts[idx], tri[:, 0], tri[:, 1], tri[:, 2]))
    return best


def symmetric_distance(a: trimesh.Trimesh, b: trimesh.Trimesh) -> np.ndarray:
    """Vertex-to-surface distances both ways (a's vertices to b, b's to a)."""
    return np.concatenate([point_mesh_distance(np.asarray(a.vertices), b),
                           point_mesh_distance(np.asarray(b.vertices), a)])


def int_stats(rec) -> dict:
    """The counts and flags of `rec.stats` (the float ones carry units or rounding)."""
    return {k: v for k, v in rec.stats.items() if isinstance(v, (bool, int, np.integer))}


def boundary_edges(mesh: trimesh.Trimesh) -> int:
    _, count = np.unique(np.sort(mesh.edges, axis=1), axis=0, return_counts=True)
    return int((count == 1).sum())


# ------------------------------------------------------------------------ permutation

@pytest.mark.parametrize("name", ["torus", "sphere_noisy"])
def test_a_permutation_of_the_points_gives_the_identical_mesh(name):
    """Faces, vertices, vertex normals and stats, array for array. Two of the torus's points
    share a Morton cell: their order comes from their coordinates, not the input's."""
    ref = base(name)
    perm = np.random.default_rng(1).permutation(len(points(name)))
    rec = reconstruct(PointCloud(points(name)[perm]), resolution=RES)
    np.testing.assert_array_equal(rec.mesh.faces, ref.mesh.faces)
    np.testing.assert_array_equal(rec.mesh.vertices, ref.mesh.vertices)
    np.testing.assert_array_equal(rec.mesh.vertex_normals, ref.mesh.vertex_normals)
    assert rec.stats == ref.stats


# ------------------------------------------------------------------------ uniform scale

@pytest.mark.parametrize("name, factor", [("torus", 1024.0), ("sphere_noisy", 2.0 ** -10)])
def test_a_power_of_two_scale_gives_the_same_mesh_bit_for_bit(name, factor):
    # The canonical cloud is bit-identical, so is everything after it; only the map back
    # (x = p * scale + center) differs, by the factor, exactly.
    ref = base(name)
    rec = reconstruct(PointCloud(points(name) * factor), resolution=RES)
    np.testing.assert_array_equal(rec.canonical.cloud.points, ref.canonical.cloud.points)
    np.testing.assert_array_equal(rec.mesh.faces, ref.mesh.faces)
    np.testing.assert_array_equal(np.asarray(rec.mesh.vertices) / factor, ref.mesh.vertices)
    np.testing.assert_array_equal(rec.mesh.vertex_normals, ref.mesh.vertex_normals)
    assert int_stats(rec) == int_stats(ref)
    assert rec.stats["median_bandwidth"] / factor == ref.stats["median_bandwidth"]


@pytest.mark.parametrize("factor", [1000.0, 0.001])
@pytest.mark.parametrize("name", list(CLOUDS))
def test_a_uniform_scale_gives_the_same_mesh_scaled_up_to_rounding(name, factor):
    # Measured: the same faces, vertices within 1.8e-13 of a cell, normals within 1e-13.
    ref = base(name)
    rec = reconstruct(PointCloud(points(name) * factor), resolution=RES)
    np.testing.assert_array_equal(rec.mesh.faces, ref.mesh.faces)
    dv = np.abs(np.asarray(rec.mesh.vertices) / factor - ref.mesh.vertices).max()
    assert dv <= 1e-10 * cell(ref), f"vertices moved by {dv / cell(ref):.3g} of a cell"
    assert np.abs(np.asarray(rec.mesh.vertex_normals) - ref.mesh.vertex_normals).max() <= 1e-9
    assert int_stats(rec) == int_stats(ref)
    assert rec.stats["median_bandwidth"] / factor == pytest.approx(ref.stats["median_bandwidth"], rel=1e-12)


# ------------------------------------------------------------------------ rigid motion

QUARTER_TURNS = {"z": np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                 "x": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])}


@pytest.mark.parametrize("name, axis", [("torus", "z"), ("sphere_noisy", "x")])
def test_a_quarter_turn_and_a_power_of_two_shift_give_the_same_polygons(name, axis):
    """Exact case: the canonical cloud is the same point set (bit for bit), the grid maps
    onto itself. Measured: every vertex within 4e-13 of a cell of one of the original's
    (a bijection), the same face count, per cell the same polygon; 17-24 % of the triangles
    split their quadrilateral along the other diagonal (the marching-cubes table), which
    moves the volume by at most 3.6e-5 (relative) and the area by 1.5e-6."""
    ref = base(name)
    rot = QUARTER_TURNS[axis]
    rec = reconstruct(PointCloud(points(name) @ rot.T + SHIFT), resolution=RES)
    h = cell(ref)
    # The same canonical point set (in another order: the Morton order turns with the cloud).
    moved = rec.canonical.cloud.points @ rot
    as_rows = lambda a: np.unique(a, axis=0)  # noqa: E731
    np.testing.assert_array_equal(as_rows(moved), as_rows(ref.canonical.cloud.points))
    assert len(rec.mesh.faces) == len(ref.mesh.faces)
    assert len(rec.mesh.vertices) == len(ref.mesh.vertices)

    v = (np.asarray(rec.mesh.vertices) - SHIFT) @ rot
    d, match = cKDTree(ref.mesh.vertices).query(v)
    assert d.max() <= 1e-9 * h, f"a vertex moved by {d.max() / h:.3g} of a cell"
    assert np.unique(match).size == len(match), "two vertices fell onto one"

    g = ref.mesh.metadata["grid"]
    origin = np.asarray(g["origin"]) * ref.canonical.scale + ref.canonical.center

    def polygons(verts, faces):
        """{marching-cubes cell: the vertices its triangles use}, in the original's numbering."""
        ijk = np.floor((verts[faces].mean(axis=1) - origin) / h).astype(np.int64)
        out: dict = {}
        for c, tri in zip(map(tuple, ijk), faces):
            out.setdefault(c, set()).update(tri.tolist())
        return out

    ref_v = np.asarray(ref.mesh.vertices)
    assert polygons(ref_v, match[np.asarray(rec.mesh.faces)]) == polygons(ref_v, np.asarray(ref.mesh.faces))
    moved_mesh = trimesh.Trimesh(v, rec.mesh.faces, process=False)
    assert moved_mesh.volume == pytest.approx(ref.mesh.volume, rel=2e-4)  # > 0: still outward
    assert moved_mesh.area == pytest.approx(ref.mesh.area, rel=1e-5)
    assert int_stats(rec) == int_stats(ref)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", list(CLOUDS))
def test_a_rigid_motion_moves_the_surface_with_the_cloud(name, seed):
    """Any rotation and shift. The grid turns with the bounding box (its spacing in input
    units changed by up to 6 %), so the mesh is the same surface sampled on another grid.

    Measured over 12 rotations of each cloud (these two among them): the MLS field at the
    original's vertices agrees to 5.1e-8 of a cell; vertex-to-surface distance both ways:
    median 0.012-0.018, 99th percentile 0.095-0.111, max 0.23-0.65 of a cell (the
    original's own vertices lie up to 0.3 of a cell off its field's zero set: marching
    cubes' error on a grid this coarse; the max is where two such errors meet). Nearest-
    vertex distance is no measure here (99th percentile 0.66-0.68 of a cell at every
    rotation: it sees where vertices sit on the grid's edges, not the surface). Area within
    0.07 %; faces x spacing^2 within 3.2 % (raw face counts moved by up to 23 % with the
    spacing, and the count depends on how the surface lies in the grid). The sphere stays
    one closed component of Euler number 2; the torus one component with a handful of
    grid-dependent boundary edges (3-27; 12 unrotated).
    """
    ref = base(name)
    rot = Rotation.random(random_state=seed).as_matrix()
    shift = np.random.default_rng(seed).normal(size=3) * 10.0
    rec = reconstruct(PointCloud(points(name) @ rot.T + shift), resolution=RES)
    h = cell(ref)

    # The surface itself: the two fields, in input units, at the same places.
    x = np.asarray(ref.mesh.vertices)
    f_ref = ref.field.value((x - ref.canonical.center) / ref.canonical.scale) * ref.canonical.scale
    f_rec = rec.field.value((x @ rot.T + shift - rec.canonical.center) / rec.canonical.scale) * rec.canonical.scale
    assert np.abs(f_rec - f_ref).max() <= 1e-6 * h

    # The mesh, moved back.
    moved = trimesh.Trimesh((np.asarray(rec.mesh.vertices) - shift) @ rot, rec.mesh.faces, process=False)
    d = symmetric_distance(moved, ref.mesh) / h
    assert np.median(d) <= 0.04
    assert np.percentile(d, 99) <= 0.15
    assert d.max() <= 1.0
    assert moved.area == pytest.approx(ref.mesh.area, rel=2e-3)
    faces_per_area = len(rec.mesh.faces) * cell(rec) ** 2 / (len(ref.mesh.faces) * h ** 2)
    assert faces_per_area == pytest.approx(1.0, abs=0.05)
    assert len(moved.split(only_watertight=False)) == len(ref.mesh.split(only_watertight=False)) == 1
    if name == "sphere_noisy":
        assert rec.stats["watertight"] and ref.stats["watertight"]
        assert moved.euler_number == ref.mesh.euler_number == 2
    else:
        assert boundary_edges(moved) <= 40
    for key in ("points_after_preprocess", "points_used", "graph_edges", "support_points"):
        assert rec.stats[key] == ref.stats[key], key


# ------------------------------------------------------------------------ order-free preprocessing

def test_a_permutation_of_near_twin_points_gives_the_identical_mesh():
    """600 of the torus's points with a twin 1e-5 of the extent away (1,159 points share a
    Morton cell; a stable sort kept their input order and moved 44 of 3,797 vertices by up
    to 6.7e-16): `spatial_order` breaks such ties by the coordinates."""
    p = points("torus")
    twins = p[:600] + np.random.default_rng(3).normal(size=(600, 3)) * 1e-5 * np.ptp(p, axis=0).max()
    cloud = np.concatenate([p, twins])
    perm = np.random.default_rng(0).permutation(len(cloud))
    a = reconstruct(PointCloud(cloud), resolution=RES)
    b = reconstruct(PointCloud(cloud[perm]), resolution=RES)
    np.testing.assert_array_equal(b.mesh.faces, a.mesh.faces)
    np.testing.assert_array_equal(b.mesh.vertices, a.mesh.vertices)


def test_a_permutation_of_duplicates_with_different_normals_gives_the_identical_mesh():
    """Exact duplicates with different normals: the first occurrence was kept, so the mesh
    followed the input order (vertices moved by up to 3.5e-3 of a cell); now the smallest
    (position, normal, colour) row is."""
    c = sample_surface(get_shape("torus"), 3000, rng=7)
    p, n = c.points, c.normals
    other = n[:300] + 0.3 * np.random.default_rng(5).normal(size=(300, 3))
    other /= np.linalg.norm(other, axis=1, keepdims=True)
    pts, nrm = np.concatenate([p, p[:300]]), np.concatenate([n, other])
    perm = np.random.default_rng(0).permutation(len(pts))
    a = reconstruct(PointCloud(pts, nrm), resolution=RES)
    b = reconstruct(PointCloud(pts[perm], nrm[perm]), resolution=RES)
    np.testing.assert_array_equal(b.mesh.faces, a.mesh.faces)
    np.testing.assert_array_equal(b.mesh.vertices, a.mesh.vertices)
