"""`meshclean.close_punched_holes`: the small holes the slope test punches into a smooth surface are
closed, wound like their neighbours; holes at a crease, holes that were there before and long rims
stay open."""
from types import SimpleNamespace

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from reconstruction.meshclean import PUNCHED_HOLE_EDGES, close_punched_holes, is_watertight
from reconstruction.meshdata import MeshData


def _sphere_mesh():
    m = trimesh.creation.icosphere(4)  # 5120 faces, radius 1
    v = np.asarray(m.vertices)
    return MeshData(v, np.asarray(m.faces), vertex_normals=v / np.linalg.norm(v, axis=1, keepdims=True))


def _field(points, normals):
    """What `close_punched_holes` reads of an MLSField: its points' KD-tree and normals."""
    return SimpleNamespace(points=points, point_normals=normals, tree=cKDTree(points))


def _sphere_field(n=4000, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return _field(p, p.copy())


def _patch(mesh, centre, radius):
    """(F,) bool: the faces whose centroid lies within `radius` of `centre`."""
    c = mesh.vertices[mesh.faces].mean(axis=1)
    return np.linalg.norm(c - centre, axis=1) < radius


def test_a_small_hole_in_a_smooth_surface_is_closed_and_wound_like_its_neighbours():
    mesh = _sphere_mesh()
    dropped = _patch(mesh, np.array([0.0, 0.0, 1.0]), 0.06)
    assert 3 <= dropped.sum() <= 12
    out, closed = close_punched_holes(mesh, dropped, _sphere_field())
    assert closed == 1
    assert is_watertight(out.faces, len(out.vertices))
    t = trimesh.Trimesh(out.vertices, out.faces, process=False)
    assert t.is_winding_consistent and t.volume > 0
    # the fan's new vertex: the rim's centroid, with the rim's mean normal
    assert len(out.vertices) == len(mesh.vertices) - len(np.setdiff1d(np.unique(mesh.faces[dropped]),
                                                                        np.unique(mesh.faces[~dropped]))) + 1
    assert abs(np.linalg.norm(out.vertex_normals, axis=1) - 1).max() < 1e-9
    assert out.vertices[-1, 2] > 0.99 and out.vertex_normals[-1, 2] > 0.999


def test_holes_that_are_not_the_slope_tests_stay_open():
    mesh = _sphere_mesh()
    field = _sphere_field()
    top = _patch(mesh, np.array([0.0, 0.0, 1.0]), 0.06)
    # A hole that was there before (a scan's): its faces are gone before the slope test runs.
    before = MeshData(mesh.vertices, mesh.faces[~top], vertex_normals=mesh.vertex_normals)
    side = _patch(before, np.array([1.0, 0.0, 0.0]), 0.06)
    out, closed = close_punched_holes(before, side, field)
    assert closed == 1 and not is_watertight(out.faces, len(out.vertices))
    # A punched hole that runs into an old one is not closed either (the rim is partly old).
    near = _patch(before, np.array([0.0, 0.1, 0.995]), 0.06)
    assert near.any()
    out, closed = close_punched_holes(before, near, field)
    assert closed == 0
    # A long rim: a hole wider than PUNCHED_HOLE_EDGES edges.
    wide = _patch(mesh, np.array([0.0, 0.0, 1.0]), 0.3)
    out, closed = close_punched_holes(mesh, wide, field)
    assert closed == 0 and len(out.faces) == (~wide).sum()
    rim = trimesh.Trimesh(out.vertices, out.faces, process=False).outline().entities[0].points
    assert len(rim) - 1 > PUNCHED_HOLE_EDGES
    # Without a field, nothing is closed.
    assert close_punched_holes(mesh, top)[1] == 0


def test_a_hole_at_a_crease_or_between_two_sheets_stays_open():
    mesh = _sphere_mesh()
    dropped = _patch(mesh, np.array([0.0, 0.0, 1.0]), 0.06)
    field = _sphere_field()
    # the points near the hole: one of them on a second face, its normal 90 degrees off
    near = np.argsort(np.linalg.norm(field.points - [0.0, 0.0, 1.0], axis=1))[:5]
    bent = field.point_normals.copy()
    bent[near[2]] = [1.0, 0.0, 0.0]
    assert close_punched_holes(mesh, dropped, _field(field.points, bent))[1] == 0
    # ... or on the opposite sheet of a thin wall
    flipped = field.point_normals.copy()
    flipped[near[3]] *= -1
    assert close_punched_holes(mesh, dropped, _field(field.points, flipped))[1] == 0
    # ... and a rim whose own vertex normals disagree (a fin's base)
    vn = mesh.vertex_normals.copy()
    rim_v = np.intersect1d(np.unique(mesh.faces[dropped]), np.unique(mesh.faces[~dropped]))
    vn[rim_v[::2]] = [1.0, 0.0, 0.0]
    twisted = MeshData(mesh.vertices, mesh.faces, vertex_normals=vn)
    assert close_punched_holes(twisted, dropped, field)[1] == 0
