"""Triangle meshes to and from PLY, OBJ, STL, OFF and GLB through trimesh."""
from __future__ import annotations

import io

import numpy as np

from .._validate import as_points
from ..errors import CloudFormatError

__all__ = ["as_trimesh", "encode_mesh", "decode_mesh"]

_DIGITS = 12  # decimals of OBJ/OFF text: sub-nanometre for coordinates in metres


def as_trimesh(mesh):
    """A `trimesh.Trimesh` (process=False, so vertex order is kept) from any mesh-like input.

    Parameters
    ----------
    mesh : trimesh.Trimesh, tuple (vertices, faces) or an object with ``vertices`` and ``faces``
        Optional per-vertex ``normals`` / ``vertex_normals`` (V, 3) and ``colors`` /
        ``vertex_colors`` (V, 3 or 4) attributes are kept.

    Raises
    ------
    TypeError
        If `mesh` has no vertices and faces.
    ValueError
        If the arrays have the wrong shapes or a face indexes a missing vertex.
    """
    import trimesh

    if isinstance(mesh, trimesh.Trimesh):
        return mesh
    if isinstance(mesh, tuple) and len(mesh) == 2:
        vertices, faces, normals, colors = mesh[0], mesh[1], None, None
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
        normals = _first(mesh, "normals", "vertex_normals")
        colors = _first(mesh, "colors", "vertex_colors")
    else:
        raise TypeError(f"mesh must be a trimesh.Trimesh, a (vertices, faces) tuple or have vertices and faces, "
                        f"got {type(mesh).__name__}")
    vertices = as_points(vertices, name="mesh.vertices")
    faces = np.asarray(faces)
    if faces.size == 0:
        faces = faces.reshape(0, 3)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"mesh.faces must have shape (F, 3) and an integer dtype, got {faces.shape} {faces.dtype}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"mesh.faces must index the {len(vertices)} vertices, got indices in "
                         f"[{faces.min()}, {faces.max()}]")
    kwargs = {}
    if normals is not None:
        kwargs["vertex_normals"] = as_points(normals, name="mesh.normals")
        if len(kwargs["vertex_normals"]) != len(vertices):
            raise ValueError(f"mesh.normals must have shape ({len(vertices)}, 3), got {kwargs['vertex_normals'].shape}")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.ndim != 2 or colors.shape[0] != len(vertices) or colors.shape[1] not in (3, 4):
            raise ValueError(f"mesh.colors must have shape ({len(vertices)}, 3 or 4), got {colors.shape}")
        if np.issubdtype(colors.dtype, np.floating):
            colors = np.rint(np.clip(colors, 0, 1) * 255)
        kwargs["vertex_colors"] = colors.astype(np.uint8)
    return trimesh.Trimesh(vertices=vertices, faces=faces.astype(np.int64), process=False, **kwargs)


def _first(obj, *names):
    for name in names:
        value = getattr(obj, name, None)
        if value is not None:
            return value
    return None


#: Float types a PLY's positions and normals may be written as.
PLY_PRECISIONS = {"float32": ("<f4", "float"), "float64": ("<f8", "double")}


def encode_mesh(mesh, fmt: str, *, name: str | None = None, precision: str = "float32") -> bytes:
    """Encode a mesh; vertex normals go to PLY, OBJ and GLB, vertex colours to PLY, OBJ and GLB.

    `name` is the OBJ object's name (``o NAME``; none when None), never a name the mesh
    carried from the file it was read from. `precision` is the PLY's float type: "float32"
    (half the bytes; 1e-7 of the model's size, far below any scan's noise) or "float64"
    (exact).

    PLY is written here (binary little endian, positions and normals as `precision`, colours
    as uchar, faces as 'list uchar int'); the others through trimesh (OBJ and OFF with 12
    decimals, GLB in float32 as glTF requires). STL has no vertex attributes (face normals only);
    trimesh's OFF writer keeps positions and faces only.
    """
    from ..meshdata import MeshData

    if fmt == "ply" and precision not in PLY_PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PLY_PRECISIONS)}, got {precision!r}")
    if fmt == "ply" and isinstance(mesh, MeshData):  # the pipeline's own: no trimesh needed
        return _ply_bytes(mesh.vertices, mesh.vertex_normals, mesh.vertex_colors, mesh.faces, precision)
    import trimesh
    from trimesh import exchange

    m = as_trimesh(mesh)
    normals = "vertex_normals" in m._cache
    if fmt == "ply":
        return _ply_bytes(m.vertices, m.vertex_normals if normals else None,
                          m.visual.vertex_colors if m.visual.kind == "vertex" else None, m.faces, precision)
    if fmt == "obj":
        # trimesh names the object after metadata["name"] (a read sets it to the old file name).
        old = m.metadata.pop("name", None)
        if name:
            m.metadata["name"] = " ".join(str(name).split())  # one line, no line breaks
        try:
            return exchange.obj.export_obj(m, include_normals=normals, include_color=True, include_texture=False,
                                           digits=_DIGITS).encode("utf-8")
        finally:
            m.metadata.pop("name", None)
            if old is not None:
                m.metadata["name"] = old
    if fmt == "stl":
        return exchange.stl.export_stl(m)
    if fmt == "off":
        return exchange.off.export_off(m, digits=_DIGITS).encode("ascii")
    if fmt == "glb":
        return exchange.gltf.export_glb(trimesh.Scene(m), include_normals=normals)
    raise AssertionError(fmt)  # pragma: no cover - callers validate the format


def _ply_bytes(vertices, normals, colors, faces, precision: str = "float32") -> bytes:
    """Binary PLY of vertices (V, 3), optional normals (V, 3) and RGBA colours (V, 4) and faces."""
    head = ply_header(len(vertices), len(faces), normals=normals is not None, colors=colors is not None,
                      precision=precision)
    return head + ply_vertex_bytes(vertices, normals, colors, precision) + ply_face_bytes(faces)


def _ply_fields(normals: bool, colors: bool, precision: str):
    code, _ = PLY_PRECISIONS[precision]
    fields = [("x", code), ("y", code), ("z", code)]
    if normals:
        fields += [("nx", code), ("ny", code), ("nz", code)]
    if colors:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
    return fields


def ply_header(n_vertices: int, n_faces: int, *, normals: bool, colors: bool, precision: str = "float32") -> bytes:
    """The header of the binary PLY `_ply_bytes` writes; with `ply_vertex_bytes` and
    `ply_face_bytes` a mesh can be written in pieces (`reconstruction.assemble`)."""
    code, word = PLY_PRECISIONS[precision]
    lines = ["ply", "format binary_little_endian 1.0", "comment written by recon (reconstruction.io)",
             f"element vertex {int(n_vertices)}"]
    lines += [f"property {word if c == code else 'uchar'} {n}" for n, c in _ply_fields(normals, colors, precision)]
    lines += [f"element face {int(n_faces)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


def ply_vertex_bytes(vertices, normals, colors, precision: str = "float32") -> bytes:
    """The vertex rows of a binary PLY (see `ply_header`); colours RGB or RGBA uint8."""
    columns = [np.asarray(vertices)]
    if normals is not None:
        columns.append(np.asarray(normals))
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8)
        if colors.shape[1] == 3:
            colors = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1)
        columns.append(colors)
    vertex = np.empty(len(columns[0]), dtype=_ply_fields(normals is not None, colors is not None, precision))
    names = iter(vertex.dtype.names)
    for block in columns:
        for j in range(block.shape[1]):  # a loop over the few columns
            vertex[next(names)] = block[:, j]
    return vertex.tobytes()


def ply_face_bytes(faces) -> bytes:
    """The face rows of a binary PLY (see `ply_header`): a count byte and three int32 each."""
    face_rows = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_rows["n"] = 3
    face_rows["v"] = faces
    return face_rows.tobytes()


def decode_mesh(data: bytes, fmt: str):
    """Decode mesh bytes with trimesh into one `trimesh.Trimesh` (process=False).

    Raises
    ------
    CloudFormatError
        If trimesh cannot parse the data or it holds no triangles.
    """
    import trimesh

    try:
        # force="mesh" would drop stored vertex normals, so a one-geometry scene is unwrapped here.
        mesh = trimesh.load(io.BytesIO(data), file_type=fmt, process=False)
        if isinstance(mesh, trimesh.Scene):
            geometry = list(mesh.geometry.values())
            one = len(geometry) == 1 and len(mesh.graph.nodes_geometry) == 1
            if one and np.allclose(mesh.graph[mesh.graph.nodes_geometry[0]][0], np.eye(4)):
                mesh = geometry[0]
            else:
                mesh = mesh.to_mesh()
    except Exception as exc:  # trimesh raises many kinds on bad bytes
        raise CloudFormatError(f"{fmt.upper()}: the mesh could not be read: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise CloudFormatError(f"{fmt.upper()}: the data holds no triangles")
    return mesh
