"""Argument validation at the public boundary: one helper per kind of argument."""
from __future__ import annotations

import numbers
from typing import NamedTuple

import numpy as np


def as_points(x, *, name: str = "points", allow_nan: bool = False) -> np.ndarray:
    """Return `x` as a C-contiguous (N, 3) float64 array or raise naming `name`.

    Raises
    ------
    TypeError
        If `x` is not numeric.
    ValueError
        If the shape is not (N, 3) or an entry is NaN/inf (unless `allow_nan`).
    """
    try:
        a = np.asarray(x)
    except Exception as exc:  # pragma: no cover - numpy raises many kinds here
        raise TypeError(f"{name} must be an array of numbers, got {type(x).__name__}") from exc
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise TypeError(f"{name} must be an array of numbers, got dtype {a.dtype}")
    if a.ndim == 1 and a.shape[0] == 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}; use x[None] for one point")
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if not allow_nan and not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
        raise ValueError(f"{name} must be finite, got NaN or inf in row {bad}")
    return a


def as_vector(x, *, name: str, size: int = 3) -> np.ndarray:
    """Return `x` as a finite float64 vector of length `size` or raise naming `name`."""
    a = np.asarray(x, dtype=np.float64) if _numeric(x) else None
    if a is None:
        raise TypeError(f"{name} must be a sequence of {size} numbers, got {type(x).__name__}")
    if a.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


def positive(x, *, name: str, allow_zero: bool = False) -> float:
    """Return `x` as a float that is > 0 (>= 0 with `allow_zero`) and finite, else raise."""
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(x).__name__}")
    v = float(x)
    ok = v >= 0 if allow_zero else v > 0
    if not np.isfinite(v) or not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {x!r}")
    return v


def integer(x, *, name: str, minimum: int | None = None, maximum: int | None = None) -> int:
    """Return `x` as an int in [`minimum`, `maximum`] (either bound optional), else raise naming `name`.

    Python and numpy integers are accepted. bool is not (``True`` as a count is
    a bug at the call site), and neither is a float, even an integral one such
    as 3.0: a count that arrives as a float was computed somewhere and is
    better rounded there, on purpose, than truncated here.

    Raises
    ------
    TypeError
        If `x` is not an integer.
    ValueError
        If `x` is below `minimum` or above `maximum`.
    """
    if isinstance(x, bool) or not isinstance(x, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(x).__name__}")
    v = int(x)
    if minimum is not None and v < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {v}")
    return v


class MeshArrays(NamedTuple):
    """A triangle mesh as validated arrays: `vertices` (V, 3) float64 and `faces` (F, 3) int64, both C-contiguous.

    It has the ``vertices`` / ``faces`` attributes every mesh argument of the
    library reads, so it can be passed wherever a ``trimesh.Trimesh`` can.
    """

    vertices: np.ndarray
    faces: np.ndarray


def as_mesh(mesh, *, name: str = "mesh") -> MeshArrays:
    """Return the ``vertices`` and ``faces`` of `mesh` as `MeshArrays`, or raise naming `name`.

    `mesh` is a ``trimesh.Trimesh`` or any object with ``vertices`` (V, 3)
    and ``faces`` (F, 3) integer indices into them; at least one face.

    Raises
    ------
    TypeError, ValueError
        As `as_points` for the vertices (named ``{name}.vertices``).
    ValueError
        If there is no face, the faces are not an (F, 3) integer array, or an
        index is outside the vertices.
    """
    v = as_points(np.asarray(mesh.vertices), name=f"{name}.vertices")
    f = np.asarray(mesh.faces)
    if f.size == 0:
        raise ValueError(f"{name} must be a mesh with at least one face, got an empty mesh")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name}.faces must be an (F, 3) integer array, got shape {f.shape} dtype {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"{name}.faces must index {v.shape[0]} vertices, got indices in [{f.min()}, {f.max()}]")
    return MeshArrays(v, np.ascontiguousarray(f, dtype=np.int64))


def choice(x, *, name: str, allowed) -> str:
    """Return `x` if it is one of `allowed`, else raise listing them."""
    if x not in allowed:
        raise ValueError(f"{name} must be one of {sorted(allowed)}, got {x!r}")
    return x


def _numeric(x) -> bool:
    try:
        a = np.asarray(x)
    except Exception:
        return False
    return a.dtype != object and (np.issubdtype(a.dtype, np.number) or a.dtype == bool)
