"""A triangle mesh as plain arrays, for the pipeline's own steps: no trimesh until one is asked for.

`import trimesh` takes 0.85 s (networkx, scipy.optimize, ...) on top of what the pipeline needs,
and a `trimesh.Trimesh` hashes its arrays on every change; the command line reads a cloud,
reconstructs and writes a PLY without needing either. So marching cubes, the clean-up and the
PLY writer pass `MeshData` along, and `Reconstruction.mesh` (like the public
`polygonize.marching_cubes`) converts it once, on first access.
"""
from __future__ import annotations

import numpy as np

__all__ = ["MeshData"]


class MeshData:
    """Vertices (V, 3) float, faces (F, 3) int, optional vertex normals (V, 3) and RGBA colours
    (V, 4) uint8, and a metadata dict; the attribute names are trimesh's, so the functions that
    read a mesh take either."""

    __slots__ = ("vertices", "faces", "vertex_normals", "vertex_colors", "metadata")

    def __init__(self, vertices, faces, vertex_normals=None, vertex_colors=None, metadata=None):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self.vertex_normals = None if vertex_normals is None else np.asarray(vertex_normals, dtype=np.float64)
        self.vertex_colors = None if vertex_colors is None else np.asarray(vertex_colors, dtype=np.uint8)
        self.metadata = {} if metadata is None else dict(metadata)

    def __len__(self) -> int:
        return len(self.faces)

    def __repr__(self) -> str:
        return f"MeshData(vertices={self.vertices.shape}, faces={self.faces.shape})"

    def to_trimesh(self):
        """The same mesh as a `trimesh.Trimesh` (process=False: order and duplicates kept)."""
        import trimesh

        m = trimesh.Trimesh(vertices=self.vertices, faces=self.faces, vertex_normals=self.vertex_normals,
                            vertex_colors=self.vertex_colors, process=False)
        m.metadata.update(self.metadata)
        return m
