"""PointCloud: the immutable holder of points and their optional per-point attributes."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._validate import as_points

__all__ = ["PointCloud"]


@dataclass(frozen=True)
class PointCloud:
    """Points with optional normals, colours and scanner viewpoints.

    Parameters
    ----------
    points : (N, 3) float64
    normals : (N, 3) float64 or None
        Unit normals, oriented outward when known.
    colors : (N, 3) uint8 or None
    viewpoints : (N, 3) float64 or None
        Position of the scanner that saw each point (orients normals towards it).
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    viewpoints: np.ndarray | None = None
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        p = as_points(self.points, name="points")
        object.__setattr__(self, "points", p)
        n = p.shape[0]
        for name in ("normals", "viewpoints"):
            v = getattr(self, name)
            if v is not None:
                v = as_points(v, name=name)
                if v.shape[0] != n:
                    raise ValueError(f"{name} must have shape ({n}, 3) like points, got {v.shape}")
                object.__setattr__(self, name, v)
        if self.colors is not None:
            c = np.asarray(self.colors)
            if c.shape != (n, 3):
                raise ValueError(f"colors must have shape ({n}, 3) like points, got {c.shape}")
            if np.issubdtype(c.dtype, np.floating):
                if np.nanmax(c, initial=0) <= 1.0:
                    c = c * 255.0
                c = np.clip(np.rint(c), 0, 255)
            object.__setattr__(self, "colors", np.ascontiguousarray(c, dtype=np.uint8))

    def __len__(self) -> int:
        return self.points.shape[0]

    def subset(self, index) -> "PointCloud":
        """The cloud restricted to `index` (a boolean mask or integer indices)."""
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return PointCloud(self.points[index], pick(self.normals), pick(self.colors), pick(self.viewpoints),
                          dict(self.meta))

    def replace(self, **changes) -> "PointCloud":
        """A copy with some attributes replaced."""
        d = dict(points=self.points, normals=self.normals, colors=self.colors, viewpoints=self.viewpoints,
                 meta=dict(self.meta))
        d.update(changes)
        return PointCloud(**d)
