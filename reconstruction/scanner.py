"""Virtual scanners: area-uniform surface sampling and multi-view range scans of any Field -> PointCloud.

Both return clouds with known ground truth (the exact surface, its true
normals, which points are outliers and which viewpoint saw each point), which
is what the accuracy tests and benchmarks of the project measure against.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ._validate import as_points, as_vector, integer, positive
from .cloud import PointCloud
from .errors import EmptySurfaceError
from .fields.base import AABB, Field
from .roots import illinois_many
from .sampling import sample_triangles

__all__ = ["sample_surface", "scan", "orbit_viewpoints", "density_from_spec"]

_AXES = {"x": 0, "y": 1, "z": 2, 0: 0, 1: 1, 2: 2}


# ---------------------------------------------------------------- validation helpers

def _fraction(x, *, name: str, upper_open: bool = False) -> float:
    v = positive(x, name=name, allow_zero=True)
    if v > 1 or (upper_open and v >= 1):
        bound = "[0, 1)" if upper_open else "[0, 1]"
        raise ValueError(f"{name} must be in {bound}, got {x!r}")
    return v


def _as_field(field) -> Field:
    if not isinstance(field, Field):
        raise TypeError(f"field must be a Field, got {type(field).__name__}")
    return field


def density_from_spec(density, bounds: AABB) -> Callable[[np.ndarray], np.ndarray] | None:
    """Turn a `density` argument of `sample_surface` into a callable (N, 3) -> (N,) or None.

    Parameters
    ----------
    density : None, callable or (axis, min_ratio)
        A callable returns the relative density (>= 0, any scale) at points.
        The pair ``(axis, min_ratio)`` (axis 0/1/2 or "x"/"y"/"z", min_ratio in
        (0, 1]) is a linear ramp from `min_ratio` at ``bounds.lo[axis]`` to 1 at
        ``bounds.hi[axis]``.
    bounds : AABB
        The box the ramp spans.

    Raises
    ------
    TypeError
        If `density` is neither None, a callable nor a pair.
    ValueError
        If the axis or the ratio is out of range.
    """
    if density is None or callable(density):
        return density
    if not isinstance(density, (tuple, list)) or len(density) != 2:
        raise TypeError(f"density must be None, a callable or a pair (axis, min_ratio), got {density!r}")
    axis, ratio = density
    key = axis.lower() if isinstance(axis, str) else axis
    if isinstance(key, bool) or key not in _AXES:
        raise ValueError(f"density axis must be one of 0, 1, 2, 'x', 'y', 'z', got {axis!r}")
    k = _AXES[key]
    r = positive(ratio, name="density min_ratio")
    if r > 1:
        raise ValueError(f"density min_ratio must be in (0, 1], got {ratio!r}")
    lo, hi = float(bounds.lo[k]), float(bounds.hi[k])
    span = hi - lo if hi > lo else 1.0

    def ramp(p: np.ndarray) -> np.ndarray:
        u = np.clip((p[:, k] - lo) / span, 0.0, 1.0)
        return r + (1.0 - r) * u

    return ramp


# ---------------------------------------------------------------- surface sampling

def _mesh_triangles(field: Field, resolution: int) -> tuple[np.ndarray, float]:
    """Triangles (F, 3, 3) of the marching-cubes mesh and its voxel size."""
    from .polygonize import marching_cubes

    try:
        mesh = marching_cubes(field, resolution=resolution)
    except EmptySurfaceError as exc:
        raise EmptySurfaceError(f"the field has no surface within its bounds at resolution {resolution}") from exc
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces, dtype=np.int64)]
    if tri.shape[0] == 0:
        raise EmptySurfaceError(f"the field has no surface within its bounds at resolution {resolution}")
    grid = mesh.metadata.get("grid", {}) if isinstance(mesh.metadata, dict) else {}
    cell = float(grid.get("spacing", float(field.bounds.size.max()) / resolution))
    return tri, cell


def _project(field: Field, p: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Move points onto f = 0 along their gradient line; returns (projected, ok mask).

    The bracket grows from cell/4 to 4 cells on the side where f changes
    sign, so a point takes the nearest crossing on its gradient line (and never
    jumps to a sheet farther than that).

    Not `reconstruction.sampling.project_to_surface`: that one takes Newton
    steps re-aimed along the local gradient at every step and stops at a
    residual tolerance (a different foot, and a step can overshoot to another
    sheet of a thin shape); this one searches one fixed line inside a
    sign-change bracket, so it cannot.
    """
    m = p.shape[0]
    f0 = field.value(p)
    g = field.gradient(p)
    gn = np.linalg.norm(g, axis=1)
    ok = np.isfinite(f0) & np.isfinite(gn) & (gn > 0)
    d = np.zeros_like(p)
    d[ok] = g[ok] / gn[ok, None]
    step_sign = -np.sign(f0)  # f > 0: walk inward, f < 0: walk outward
    s_end = np.zeros(m)
    f_end = np.full(m, np.nan)
    open_ = ok & (f0 != 0)
    h = 0.25 * cell
    while h <= 4.0 * cell and open_.any():
        idx = np.flatnonzero(open_)
        s = step_sign[idx] * h
        fe = field.value(p[idx] + s[:, None] * d[idx])
        found = np.isfinite(fe) & ((fe > 0) != (f0[idx] > 0))
        s_end[idx[found]] = s[found]
        f_end[idx[found]] = fe[found]
        open_[idx[found]] = False
        h *= 2.0
    ok &= ~open_
    s_root = np.zeros(m)
    br = np.flatnonzero(ok & (f0 != 0))
    if br.size:
        def f_line(s, k):
            r = br[k]
            return field.value(p[r] + s[:, None] * d[r])

        s_root[br] = illinois_many(f_line, np.zeros(br.size), s_end[br], f0[br], f_end[br],
                                   xtol=1e-9 * cell, max_iter=100)
    return p + s_root[:, None] * d, ok


def sample_surface(field, n: int, *, noise: float = 0.0, outliers: float = 0.0, density=None, rng=None,
                   resolution: int = 128) -> PointCloud:
    """Sample `n` points area-uniformly on the exact zero set of `field`, with optional noise and outliers.

    Parameters
    ----------
    field : Field
        Any surface with finite `bounds` (f < 0 inside, gradient outward).
    n : int
        Number of points returned (inliers plus outliers), >= 0.
    noise : float, default 0.0
        Standard deviation of Gaussian noise added along the true normal, in the
        field's length units (absolute, not relative to the size). Typical
        range 0 to 1% of the bounds' diagonal.
    outliers : float, default 0.0
        Fraction in [0, 1] of the `n` points replaced by points uniform in
        ``field.bounds``; exactly ``round(outliers * n)`` of them.
    density : None, callable or (axis, min_ratio), default None
        Relative sampling density (see `density_from_spec`), applied by
        rejection against its maximum over the surface mesh. None is uniform.
    rng : int, numpy.random.Generator or None, default None
        Seed or generator; the same seed gives the same cloud, bit for bit.
    resolution : int, default 128
        Marching-cubes resolution of the mesh the candidates are drawn from
        (passed to `polygonize.marching_cubes`). It must resolve the thinnest
        feature; 64-256 is sensible.

    Returns
    -------
    PointCloud
        ``points`` (n, 3); ``normals`` the true outward unit normals at the
        noise-free surface points (outliers get random unit normals: they have
        no surface). ``meta`` holds ``outlier_mask`` (n,) bool,
        ``surface_points`` (n, 3) (the noise-free positions; outliers are their
        own), ``area`` (mesh area), ``spacing`` = sqrt(area / inliers), and the
        sampler's arguments.

    Raises
    ------
    TypeError
        If `field` is not a Field or a count is not an integer.
    ValueError
        If a fraction, the noise, the resolution or the density is out of range.
    EmptySurfaceError
        If the field has no surface within its bounds at this resolution.

    Notes
    -----
    Candidates are drawn uniformly by area from a fine marching-cubes mesh
    (`reconstruction.sampling.sample_triangles`: face chosen through the
    cumulative area, folded uniform barycentrics) and
    then moved onto f = 0 along their gradient line by the Illinois method,
    so positions are exact and the density follows the true area up to the
    mesh's O(h^2) area error. True normals are ``field.normal`` at the
    projected points. Candidates whose projection fails (no sign change within
    4 cells, zero gradient) are discarded and redrawn.
    """
    field = _as_field(field)
    n = integer(n, name="n", minimum=0)
    sigma = positive(noise, name="noise", allow_zero=True)
    frac = _fraction(outliers, name="outliers")
    resolution = integer(resolution, name="resolution", minimum=2)
    dens = density_from_spec(density, field.bounds)
    rng = np.random.default_rng(rng)

    n_out = int(round(frac * n))
    n_in = n - n_out
    tri, cell = _mesh_triangles(field, resolution)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cum = np.cumsum(area)
    total_area = float(cum[-1])
    d_max = None
    if dens is not None:
        d_max = float(np.max(_density_values(dens, tri.reshape(-1, 3))))
        if not d_max > 0:
            raise ValueError("density must be > 0 somewhere on the surface, got 0 everywhere")

    chunks, have, rounds = [], 0, 0
    while have < n_in:
        rounds += 1
        if rounds > 50:
            raise EmptySurfaceError("projection onto the surface keeps failing; raise resolution")
        need = n_in - have
        m = int(need * 1.05) + 64
        cand, _ = sample_triangles(tri, m, rng=rng, cumulative_area=cum)
        if dens is not None:
            keep = rng.random(m) * d_max < _density_values(dens, cand)
            cand = cand[keep]
        proj, ok = _project(field, cand, cell)
        proj = proj[ok]
        nrm = field.normal(proj)
        good = np.isfinite(nrm).all(axis=1)
        chunks.append((proj[good][:need], nrm[good][:need]))
        have += min(need, int(good.sum()))
    surface = np.concatenate([c[0] for c in chunks]) if chunks else np.empty((0, 3))
    normals = np.concatenate([c[1] for c in chunks]) if chunks else np.empty((0, 3))
    points = surface + sigma * rng.standard_normal(n_in)[:, None] * normals if sigma > 0 else surface.copy()

    mask = np.zeros(n, dtype=bool)
    if n_out:
        where = rng.choice(n, size=n_out, replace=False)
        mask[where] = True
        box = field.bounds
        out_p = box.lo + rng.random((n_out, 3)) * (box.hi - box.lo)
        out_n = rng.standard_normal((n_out, 3))
        out_n /= np.linalg.norm(out_n, axis=1, keepdims=True)
        all_p = np.empty((n, 3))
        all_n = np.empty((n, 3))
        all_s = np.empty((n, 3))
        all_p[mask], all_n[mask], all_s[mask] = out_p, out_n, out_p
        all_p[~mask], all_n[~mask], all_s[~mask] = points, normals, surface
        points, normals, surface = all_p, all_n, all_s

    meta = {
        "sampler": "sample_surface",
        "noise": sigma,
        "outliers": frac,
        "resolution": resolution,
        "outlier_mask": mask,
        "surface_points": surface,
        "area": total_area,
        "spacing": float(np.sqrt(total_area / n_in)) if n_in else float("nan"),
    }
    return PointCloud(points, normals, meta=meta)


def _density_values(dens, p: np.ndarray) -> np.ndarray:
    v = np.asarray(dens(p), dtype=np.float64)
    if v.shape != (p.shape[0],):
        raise ValueError(f"density must return shape ({p.shape[0]},), got {v.shape}")
    if not np.isfinite(v).all() or (v < 0).any():
        raise ValueError("density must return finite values >= 0")
    return v


# ---------------------------------------------------------------- range scans

def orbit_viewpoints(bounds: AABB, k: int, *, elevation: float = 25.0, distance: float | None = None,
                     azimuth0: float = 0.0) -> np.ndarray:
    """`k` scanner positions evenly spaced in azimuth around the centre of `bounds`.

    Parameters
    ----------
    bounds : AABB
        Box of the scanned object; the positions circle its centre.
    k : int
        Number of viewpoints, >= 1.
    elevation : float, default 25.0
        Angle above the xy-plane, degrees (z is up), in (-90, 90).
    distance : float or None, default None
        Distance from the centre; None is 1.5 times the box diagonal.
    azimuth0 : float, default 0.0
        Azimuth of the first viewpoint, degrees from +x towards +y.

    Returns
    -------
    (k, 3) float
    """
    k = integer(k, name="k", minimum=1)
    if not -90.0 < float(elevation) < 90.0:
        raise ValueError(f"elevation must be in (-90, 90) degrees, got {elevation!r}")
    dist = 1.5 * bounds.diagonal if distance is None else positive(distance, name="distance")
    az = np.deg2rad(float(azimuth0) + 360.0 * np.arange(k) / k)
    el = np.deg2rad(float(elevation))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(k, np.sin(el))], axis=1)
    return bounds.center + dist * dirs


def scan(field, viewpoints, *, width: int = 128, height: int = 128, fov: float = 40.0, target=None,
         noise: float = 0.0, dropout: float = 0.0, rng=None) -> PointCloud:
    """Range-scan `field` from each viewpoint with a pinhole camera: one point per pixel that hits.

    Parameters
    ----------
    field : Field
        The scanned surface (f < 0 inside, gradient outward).
    viewpoints : (K, 3) float
        Scanner positions; each looks at `target`.
    width, height : int, default 128
        Pixels per scan (rays per scan = width * height), each >= 1.
    fov : float, default 40.0
        Vertical field of view, degrees, in (0, 180).
    target : (3,) float or None, default None
        Point every scanner looks at; None is the centre of ``field.bounds``.
    noise : float, default 0.0
        Standard deviation of Gaussian range noise along the ray, absolute
        length units.
    dropout : float, default 0.0
        Fraction in [0, 1) of the hits of each scan dropped at random (exactly
        ``round(dropout * hits)`` per scan).
    rng : int, numpy.random.Generator or None, default None
        Seed or generator for noise and dropouts.

    Returns
    -------
    PointCloud
        ``points`` (N, 3) ordered by viewpoint then pixel; ``normals`` the true
        unit normals at the noise-free hits, flipped to face the scanner;
        ``viewpoints`` (N, 3) the position that saw each point. ``meta`` holds
        ``viewpoint_index`` (N,) int64, ``pixel_index`` (N,) int64 (row-major
        within its scan), ``surface_points`` (noise-free hits) and the
        arguments.

    Raises
    ------
    TypeError
        If `field` is not a Field or a size is not an integer.
    ValueError
        If viewpoints, the fov, noise or dropout are out of range, or a
        viewpoint coincides with the target.

    Notes
    -----
    Occlusion holes and the density falling off with distance and grazing
    angle come from the ray casting itself; nothing models them separately.
    """
    from .raycast import Camera

    field = _as_field(field)
    eyes = as_points(viewpoints, name="viewpoints")
    width = integer(width, name="width")
    height = integer(height, name="height")
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1, got {width} x {height}")
    fov = positive(fov, name="fov")
    if fov >= 180:
        raise ValueError(f"fov must be in (0, 180) degrees, got {fov!r}")
    sigma = positive(noise, name="noise", allow_zero=True)
    drop = _fraction(dropout, name="dropout", upper_open=True)
    tgt = field.bounds.center if target is None else as_vector(target, name="target")
    rng = np.random.default_rng(rng)

    pts, nrm, surf, vidx, pidx = [], [], [], [], []
    for k, eye in enumerate(eyes):
        view = tgt - eye
        if np.linalg.norm(view) == 0:
            raise ValueError(f"viewpoints[{k}] coincides with the target {tgt.tolist()}")
        up = np.array([0.0, 0.0, 1.0])
        if abs(view @ up) > 0.999 * np.linalg.norm(view):
            up = np.array([0.0, 1.0, 0.0])
        cam = Camera(eye, tgt, up, fov, width, height)
        o, d = cam.rays()
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        hits = field.intersect(o, d)
        # A hit without a defined normal (a degenerate crease point) is no measurement either.
        hit = np.flatnonzero(np.isfinite(hits.t) & np.isfinite(hits.normal).all(axis=1))
        if drop > 0 and hit.size:
            n_drop = int(round(drop * hit.size))
            keep = np.sort(rng.permutation(hit.size)[n_drop:])
            hit = hit[keep]
        t = hits.t[hit]
        s = o[hit] + t[:, None] * d[hit]
        nn = hits.normal[hit]
        nn = np.where((np.einsum("ij,ij->i", nn, d[hit]) > 0)[:, None], -nn, nn)
        if sigma > 0:
            t = t + sigma * rng.standard_normal(t.size)
        pts.append(o[hit] + t[:, None] * d[hit])
        nrm.append(nn)
        surf.append(s)
        vidx.append(np.full(hit.size, k, dtype=np.int64))
        pidx.append(hit.astype(np.int64))
    cat = lambda xs, shape: np.concatenate(xs) if xs else np.empty(shape)  # noqa: E731
    vi = cat(vidx, (0,)).astype(np.int64)
    meta = {
        "sampler": "scan",
        "noise": sigma,
        "dropout": drop,
        "width": width,
        "height": height,
        "fov": fov,
        "target": np.asarray(tgt, dtype=np.float64),
        "viewpoint_index": vi,
        "pixel_index": cat(pidx, (0,)).astype(np.int64),
        "surface_points": cat(surf, (0, 3)),
        "scanner_positions": eyes,
    }
    return PointCloud(cat(pts, (0, 3)), cat(nrm, (0, 3)), viewpoints=eyes[vi], meta=meta)
