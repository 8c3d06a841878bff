"""The tile-by-tile assembly of a tiled run's meshes (`reconstruction.assemble`, issue 9's
streamed output) against welding all of them at once (`polygonize.weld_keyed` and
`meshclean.drop_fragments`, what the driver did before): the same faces on the same keyed
vertices, the same fragments dropped (including one that spans tiles), the same
watertightness, and the streamed PLY byte for byte the PLY of the mesh in memory."""
from __future__ import annotations

import numpy as np
import pytest

from reconstruction.assemble import AssemblyPlan, assemble, seam_mask, stream_ply, tile_summary
from reconstruction.fields import quadrics
from reconstruction.fields.csg import Union
from reconstruction.io import mesh_bytes
from reconstruction.meshclean import drop_fragments, is_watertight
from reconstruction.meshdata import MeshData
from reconstruction.polygonize import mesh_bricks, weld_keyed
from reconstruction.tiles import _tile_boxes

CELLS = np.array([40, 40, 40])
ORIGIN = np.array([-1.25, -1.25, -1.25])
SPACING = 2.5 / 40


def _tiles(field, n_tiles: int, tmp_path, *, cut_faces=None):
    """Mesh `field` tile by tile on one grid (bricks of 8 cells), as `tiles._mesh_tile` does:
    the tile files and summaries, and the parts for the all-at-once weld. `cut_faces(t, faces,
    positions)`: faces a tile drops (the slope test's role), or None."""
    boxes = _tile_boxes(CELLS, 8, n_tiles)
    paths, summaries, parts = [], [], []
    for t in range(boxes.shape[0]):
        bricks, _ = mesh_bricks(field, ORIGIN, SPACING, CELLS, brick=8, cell_box=boxes[t], workers=1)
        if not bricks:
            continue
        keys, iv, faces = weld_keyed(bricks)
        if cut_faces is not None:
            faces = faces[~cut_faces(t, faces, iv)]
        # Extra columns as a tile has them: normals, colours.
        data = np.concatenate([iv, np.tile([0.0, 0.0, 1.0], (len(iv), 1)),
                               np.tile([10.0 * t, 200.0, 7.0], (len(iv), 1))], axis=1)
        labels, summary = tile_summary(keys, faces, seam_mask(keys, boxes[t], CELLS + 1))
        path = tmp_path / f"tile{t}.npz"
        np.savez(path, keys=keys, data=data, faces=faces, labels=labels, seam_index=summary["seam_index"])
        paths.append(path)
        summaries.append(summary)
        if faces.shape[0]:
            parts.append((keys, data, faces))
    return boxes, paths, summaries, parts


def _face_set(vertices, faces):
    """Faces as sorted triples of vertex rows (position columns), comparable across numberings."""
    tri = np.sort(np.round(vertices[:, :3], 12).view([("", float)] * 3).ravel()[faces], axis=1)
    return set(map(tuple, tri.tolist()))


def _two_spheres():
    # A big sphere, and a small one that is a fragment (few faces) lying across tile seams.
    return Union(quadrics.sphere(0.8), quadrics.sphere(0.12, center=(0.0, 0.0, 1.03)))


@pytest.mark.parametrize("n_tiles", [1, 8, 27])
def test_assembled_mesh_is_the_welded_mesh(tmp_path, n_tiles):
    boxes, paths, summaries, parts = _tiles(_two_spheres(), n_tiles, tmp_path)
    assert boxes.shape[0] == n_tiles
    _, data, faces = weld_keyed(parts)
    whole = MeshData(data[:, :3], faces)
    for min_fragment in (0.0, 0.05):
        ref = drop_fragments(whole, min_fragment) if min_fragment > 0 else whole
        plan = AssemblyPlan.build(summaries, min_fragment)
        mesh, watertight = assemble(paths, plan)
        assert (plan.n_vertices, plan.n_faces) == (len(mesh.vertices), len(mesh.faces))
        assert len(mesh.faces) == len(ref.faces) and len(mesh.vertices) == len(ref.vertices)
        assert _face_set(mesh.vertices, mesh.faces) == _face_set(np.asarray(ref.vertices), np.asarray(ref.faces))
        assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)  # seams welded: no duplicates
        assert watertight is is_watertight(np.asarray(ref.faces), len(ref.vertices))
        assert watertight  # two closed spheres, or one once the small one is dropped
    # The small sphere is a fragment at 5 %, and it spans tiles when cut.
    assert len(drop_fragments(whole, 0.05).faces) < len(whole.faces)


def test_an_opening_on_a_seam_is_seen(tmp_path):
    """Faces dropped in one tile next to a seam: the assembly says not watertight, as the
    welded mesh does (its open edges lie on the seam, in one tile's faces only)."""
    def cut(t, faces, iv):
        if t != 0:
            return np.zeros(len(faces), dtype=bool)
        c = iv[faces].mean(axis=1)
        return np.linalg.norm(c - c[np.argmax(c[:, 0])], axis=1) < 3.0
    boxes, paths, summaries, parts = _tiles(quadrics.sphere(0.8), 8, tmp_path, cut_faces=cut)
    _, data, faces = weld_keyed(parts)
    assert not is_watertight(faces, len(data))
    mesh, watertight = assemble(paths, AssemblyPlan.build(summaries, 0.0))
    assert not watertight
    assert _face_set(mesh.vertices, mesh.faces) == _face_set(data, faces)


def test_streamed_ply_is_the_ply_of_the_mesh_in_memory(tmp_path):
    boxes, paths, summaries, _ = _tiles(_two_spheres(), 8, tmp_path)
    plan = AssemblyPlan.build(summaries, 0.05)
    mesh, watertight = assemble(paths, plan)
    scale, center = 3.5, np.array([1.0, -2.0, 0.5])
    moved = MeshData(mesh.vertices * scale + center, mesh.faces, mesh.vertex_normals, mesh.vertex_colors)
    for precision in ("float32", "float64"):
        out = tmp_path / f"streamed-{precision}.ply"
        assert stream_ply(paths, plan, out, scale=scale, center=center, precision=precision) is watertight
        assert out.read_bytes() == mesh_bytes(moved, "ply", precision=precision)
    assert not list(tmp_path.glob(".faces-*"))  # the scratch file of the face rows is gone


def test_seam_mask_marks_exactly_the_vertices_two_tiles_share(tmp_path):
    boxes, paths, summaries, _ = _tiles(quadrics.sphere(0.8), 8, tmp_path)
    keys = [np.load(p)["keys"] for p in paths]
    seam = [set(s["seam_keys"].tolist()) for s in summaries]
    for t in range(len(keys)):
        others = set().union(*(set(keys[u].tolist()) for u in range(len(keys)) if u != t))
        shared = set(keys[t].tolist()) & others
        assert shared <= seam[t]  # every shared vertex is a seam vertex
        assert shared  # eight octants of a sphere all meet their neighbours


def _summary(faces: int, keys) -> dict:
    keys = np.asarray(keys, dtype=np.int64)
    return {"comp_faces": np.array([faces]), "comp_inner": np.array([5]), "seam_keys": keys,
            "seam_index": np.arange(keys.size), "seam_label": np.zeros(keys.size, np.int64),
            "seam_used": np.ones(keys.size, dtype=bool)}


@pytest.mark.parametrize("shared", [1, 256, 5000])
def test_a_component_cut_by_a_long_seam_is_one_component(shared):
    """Two pieces of 10 faces sharing `shared` seam vertices are one component of 20: kept at
    min_fragment 1.5 % of 1020 faces (16), where either piece alone would be dropped; a
    piece that shares nothing is dropped."""
    keys = np.arange(shared) * 5 + 1
    plan = AssemblyPlan.build([_summary(10, keys), _summary(10, keys), _summary(1000, []), _summary(10, [3])], 0.015)
    assert [k.tolist() for k in plan.keep] == [[True], [True], [True], [False]]
    assert plan.n_faces == 1020
    assert plan.n_vertices == 3 * 5 + shared  # each seam vertex written once, by the first tile
