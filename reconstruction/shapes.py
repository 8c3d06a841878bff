"""Named shapes: a registry of built-in primitives and CSG / metaball scenes, each a Field built by name.

The registry is what the CLI (`recon sample SHAPE`, `recon polygonize SHAPE`),
the sample clouds and their JSON sidecars (``{"shape": name, "params": {...}}``)
refer to. Every parameter is JSON-serialisable (numbers and lists of numbers),
so a sidecar rebuilds the exact Field.
"""
from __future__ import annotations

from types import MappingProxyType
from typing import Callable, Mapping, NamedTuple

import numpy as np

from ._validate import positive
from .fields.base import AABB, Field

__all__ = ["ShapeSpec", "SHAPES", "get_shape", "shape_names", "shape_params", "describe_shapes", "thin_wall",
           "THIN_WALLS", "cube_minus_sphere_distance", "cube_minus_sphere_creases", "cube_minus_sphere_crease_figures", "cube_minus_sphere_scan"]


class ShapeSpec(NamedTuple):
    """One named shape.

    Attributes
    ----------
    name : str
        Registry key (lower case, underscores).
    description : str
        One line, shown by ``recon sample --help``.
    build : callable
        ``build(**params) -> Field``.
    defaults : Mapping[str, object]
        Every parameter `build` takes, with its default (read-only).
    """

    name: str
    description: str
    build: Callable[..., Field]
    defaults: Mapping[str, object]


# ---------------------------------------------------------------- builders

def _slab(axis: int, half: float, box: AABB, scale: float = 1.0) -> Field:
    """The solid |x_axis| <= half as the degenerate quadric scale (x_axis^2 - half^2) (two parallel planes)."""
    from .fields.quadrics import Quadric

    q = np.zeros((4, 4))
    q[axis, axis] = scale
    q[3, 3] = -scale * half * half
    return Quadric(q, bounds=box)


def _box(half) -> Field:
    """Axis-aligned box |x_k| <= half_k as the intersection of three quadric slabs (sharp edges).

    Each slab is scaled by max(half) / half_k, so all have the same slope, 2 max(half), at their
    planes (a cube's slabs are unscaled). With plain x_k^2 - half_k^2 a thin slab's values are
    (half_k / max(half))^2 smaller and win the max inside the whole box: the gradient there
    points across the wall, and `scanner.sample_surface`, which projects along it, put no
    point on the narrow sides of `thin_wall("box")` (6 % of its area).
    """
    from .fields.csg import Intersection

    h = np.asarray(half, dtype=np.float64)
    box = AABB(-h, h.copy())
    top = float(h.max())
    return Intersection(*(_slab(k, float(h[k]), box, top / float(h[k])) for k in range(3)))


def _sphere(radius=1.0, center=(0.0, 0.0, 0.0)) -> Field:
    from .fields.quadrics import sphere

    return sphere(radius, center)


def _ellipsoid(semi_axes=(1.0, 0.7, 0.5), center=(0.0, 0.0, 0.0)) -> Field:
    from .fields.quadrics import ellipsoid

    return ellipsoid(semi_axes, center)


def _torus(R=1.0, r=0.35, center=(0.0, 0.0, 0.0)) -> Field:
    from .fields.torus import Torus

    return Torus(R, r, center=center)


def _cylinder_capped(radius=0.6, height=1.6) -> Field:
    from .fields.csg import Intersection
    from .fields.quadrics import cylinder

    r = positive(radius, name="radius")
    h = 0.5 * positive(height, name="height")
    box = AABB(np.array([-r, -r, -h]), np.array([r, r, h]))
    return Intersection(cylinder(r, bounds=box), _slab(2, h, box))


def _round_holes(points, half, radius):
    """(points, |points|, half, radius, radius of the face holes) for the two functions below."""
    x = np.asarray(points, dtype=np.float64)
    h = positive(half, name="half")
    r = positive(radius, name="radius")
    if not h < r <= np.sqrt(2.0) * h:
        raise ValueError(f"radius must be in (half, sqrt(2) half] for round face holes, got {radius!r}")
    return x, np.abs(x), h, r, np.sqrt(r * r - h * h)


def cube_minus_sphere_distance(points, *, half: float = 1.0, radius: float = 1.25) -> np.ndarray:
    """Exact distance of `points` (N, 3) to the surface of ``cube_minus_sphere`` (half < radius <=
    sqrt(2) half: each face keeps a round hole of radius sqrt(radius^2 - half^2)).

    The surface is the faces outside the ball and the sphere inside the cube, meeting at six
    rim circles; the distance is the least of the distances to the nearer face of each pair
    (the clamped foot if it lies outside the hole, else the rim), to the rims, and to the
    sphere where the radial foot lies in the cube. Ground truth at the creases, where the
    Newton projection onto the CSG field (`sampling.project_to_surface`) does not converge.
    """
    x, a, h, r, hole = _round_holes(points, half, radius)
    best = np.full(x.shape[0], np.inf)
    for i in range(3):
        j, k = [t for t in range(3) if t != i]
        rim = np.hypot(a[:, i] - h, np.hypot(x[:, j], x[:, k]) - hole)
        qj, qk = np.clip(x[:, j], -h, h), np.clip(x[:, k], -h, h)
        face = np.where(np.hypot(qj, qk) >= hole, np.hypot(a[:, i] - h, np.hypot(x[:, j] - qj, x[:, k] - qk)), rim)
        best = np.minimum(best, np.minimum(face, rim))
    norm = np.linalg.norm(x, axis=1)
    radial = (norm > 0) & (a * (r / np.where(norm > 0, norm, 1.0))[:, None] <= h).all(axis=1)
    return np.where(radial, np.minimum(best, np.abs(norm - r)), best)


def cube_minus_sphere_creases(points, *, half: float = 1.0, radius: float = 1.25):
    """Distances of `points` (N, 3) to the creases of ``cube_minus_sphere`` (same range of
    `radius` as `cube_minus_sphere_distance`): (edges, rims), to the 12 cube edges and to the six
    circles where the faces meet the spherical cavity (the knife rims)."""
    x, a, h, r, hole = _round_holes(points, half, radius)
    axes = [(i, *[t for t in range(3) if t != i]) for i in range(3)]
    edges = np.min([np.hypot(a[:, j] - h, a[:, k] - h) for _, j, k in axes], axis=0)
    rims = np.min([np.hypot(a[:, i] - h, np.hypot(x[:, j], x[:, k]) - hole) for i, j, k in axes], axis=0)
    return edges, rims


def cube_minus_sphere_scan(*, noise: float = 0.002, size: int = 128, half: float = 1.0, radius: float = 1.25):
    """``cube_minus_sphere`` as a machined part comes off a scanner: range-scanned from 8 views
    (4 from 35 degrees above, 4 from below, `size` x `size` rays each, range noise `noise`),
    positions only (viewpoints dropped). The scan `benchmarks/bench_creases.py --scan` and the
    accuracy tests use (48k points at the defaults)."""
    from .scanner import orbit_viewpoints, scan

    truth = get_shape("cube_minus_sphere", half=half, radius=radius)
    views = np.concatenate([orbit_viewpoints(truth.bounds, 4, elevation=35.0),
                            orbit_viewpoints(truth.bounds, 4, elevation=-35.0, azimuth0=45.0)])
    return scan(truth, views, width=size, height=size, noise=noise, rng=0).replace(viewpoints=None)


def cube_minus_sphere_crease_figures(mesh, tau: float, *, n_samples: int = 200_000, half: float = 1.0,
                                     radius: float = 1.25, seed: int = 0) -> dict:
    """How a mesh of ``cube_minus_sphere`` fares at its creases, from `n_samples` area samples
    of it (trimesh) and exact distances (`cube_minus_sphere_distance`: the Newton projection onto
    a CSG surface does not converge at its creases, which is where these figures look):

    - crease_share: the share of the samples within 4 tau of a crease (the 12 edges, the 6 rims);
    - precision_exact: the share of all samples within tau of the surface;
    - crease_precision, knife_precision: the same near the creases, near the knife rims only;
    - fin_area: the share of the samples near the creases that lie outside the solid and farther
      than tau from it (a sheet continued past a crease: a fin, or a blister along an edge).
    """
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n_samples, seed=seed)
    edges, rims = cube_minus_sphere_creases(pts, half=half, radius=radius)
    near = np.minimum(edges, rims) < 4 * tau
    ok = cube_minus_sphere_distance(pts, half=half, radius=radius) <= tau
    outside = get_shape("cube_minus_sphere", half=half, radius=radius).value(pts) > 0
    knife = rims < 4 * tau
    return {"crease_share": float(near.mean()), "precision_exact": float(ok.mean()),
            "crease_precision": float(ok[near].mean()), "knife_precision": float(ok[knife].mean()),
            "fin_area": float((outside & ~ok)[near].mean())}


def _cube_minus_sphere(half=1.0, radius=1.25) -> Field:
    from .fields.csg import Difference
    from .fields.quadrics import sphere

    h = positive(half, name="half")
    r = positive(radius, name="radius")
    if not h < r < np.sqrt(3.0) * h:
        raise ValueError(f"radius must be in (half, sqrt(3) half) = ({h:g}, {np.sqrt(3) * h:g}) so the sphere "
                         f"cuts the cube's faces and leaves its corners, got {radius!r}")
    return Difference(_box((h, h, h)), sphere(r))


def _metaball_blob(centers=((-0.55, 0.0, 0.0), (0.55, 0.05, 0.0), (0.0, 0.6, 0.25), (0.05, -0.35, 0.55)),
                   weights=(1.0, 1.0, 0.8, 0.7), threshold=0.3, radius=1.0, potential="wyvill") -> Field:
    from .fields.metaballs import Metaballs

    return Metaballs(np.asarray(centers, dtype=np.float64), np.asarray(weights, dtype=np.float64), threshold,
                     potential=potential, radius=radius)


def _superellipsoid(semi_axes=(1.0, 0.8, 0.6), exponents=(4.0, 4.0, 3.0)) -> Field:
    from .fields.superquadrics import Superellipsoid

    return Superellipsoid(semi_axes, exponents)


def _ratioquadric(semi_axes=(1.0, 0.8, 0.6), exponents=(3.0, 3.0, 3.0)) -> Field:
    from .fields.superquadrics import Ratioquadric

    return Ratioquadric(semi_axes, exponents)


def _supertoroid(semi_axes=(1.0, 1.0, 1.0), exponents=(4.0, 4.0, 2.0), q=0.25, r=2.0, d=1.0, e=0.3) -> Field:
    from .fields.superquadrics import Supertoroid

    return Supertoroid(semi_axes, exponents, q=q, r=r, d=d, e=e)


def _thin_plate(radius=1.0, thickness=0.05) -> Field:
    from .fields.csg import Intersection, Union
    from .fields.quadrics import cylinder
    from .fields.torus import Torus

    a = positive(radius, name="radius")
    t = positive(thickness, name="thickness")
    if not t < a:
        raise ValueError(f"thickness must be < radius, got thickness={thickness!r}, radius={radius!r}")
    h = 0.5 * t
    box = AABB(np.array([-a, -a, -h]), np.array([a, a, h]))
    # A flat disc of constant thickness t whose rim is the half-torus of tube radius t / 2:
    # the points within t / 2 of the disc of radius a (smooth, no crease where rim meets face).
    core = Intersection(cylinder(a, bounds=box), _slab(2, h, box))
    return Union(core, Torus(a, h))


def _close_spheres(radius=1.0, gap=0.1) -> Field:
    from .fields.csg import Difference
    from .fields.quadrics import sphere

    r = positive(radius, name="radius")
    g = positive(gap, name="gap")
    if not g < r:
        raise ValueError(f"gap must be < radius, got gap={gap!r}, radius={radius!r}")
    return Difference(sphere(r), sphere(r - g))


def _thin_tube(radius=0.6, height=1.6, thickness=0.05) -> Field:
    """A hollow cylinder whose wall is `thickness` thick everywhere: the ring between radius
    and radius - thickness, closed at both ends by annular caps (sharp rims)."""
    from .fields.csg import Difference, Intersection
    from .fields.quadrics import cylinder

    r = positive(radius, name="radius")
    t = positive(thickness, name="thickness")
    if not t < r:
        raise ValueError(f"thickness must be < radius, got thickness={thickness!r}, radius={radius!r}")
    h = 0.5 * positive(height, name="height")
    box = AABB(np.array([-r, -r, -h]), np.array([r, r, h]))
    return Intersection(Difference(cylinder(r, bounds=box), cylinder(r - t, bounds=box)), _slab(2, h, box))


#: The thin-wall family (`thin_wall`): a closed box, a disc plate with a rounded rim, a tube
#: and two nested spheres, each with a wall of the given thickness.
THIN_WALLS = ("box", "plate", "tube", "spheres")


def thin_wall(kind: str, thickness: float) -> Field:
    """A closed solid whose wall is `thickness` thick (the tests and `benchmarks/bench_thin_walls.py`).

    Parameters
    ----------
    kind : {"box", "plate", "tube", "spheres"}
        box: a 2 x 1.4 x thickness slab with sharp edges and corners; plate: `thin_plate`
        (a unit disc with a rounded rim); tube: a hollow cylinder of radius 0.6 and height 1.6
        with closed annular ends; spheres: `close_spheres` (shells of radius 1 and 1 - thickness).
    thickness : float
        > 0, smaller than the shape.
    """
    t = positive(thickness, name="thickness")
    if kind == "box":
        return _box((1.0, 0.7, 0.5 * t))
    if kind == "plate":
        return _thin_plate(thickness=t)
    if kind == "tube":
        return _thin_tube(thickness=t)
    if kind == "spheres":
        return _close_spheres(gap=t)
    raise ValueError(f"kind must be one of {THIN_WALLS}, got {kind!r}")


def _linked_tori(R=1.0, r=0.25) -> Field:
    from .fields.csg import Union
    from .fields.instance import Instance, rotate, translate
    from .fields.torus import Torus

    ring = Torus(R, r)
    # The second ring stands upright (about x) and is shifted by R so each passes through the other's hole.
    return Union(ring, Instance(ring, translate((R, 0.0, 0.0)) @ rotate((1.0, 0.0, 0.0), np.pi / 2)))


def _spec(name, description, build, **defaults) -> ShapeSpec:
    return ShapeSpec(name, description, build, MappingProxyType(defaults))


#: Built-in shapes by name; values are `ShapeSpec`.
SHAPES: Mapping[str, ShapeSpec] = MappingProxyType({s.name: s for s in (
    _spec("sphere", "sphere of radius 1 (quadric)", _sphere, radius=1.0, center=[0.0, 0.0, 0.0]),
    _spec("ellipsoid", "ellipsoid with semi-axes 1, 0.7, 0.5 (quadric)", _ellipsoid,
          semi_axes=[1.0, 0.7, 0.5], center=[0.0, 0.0, 0.0]),
    _spec("torus", "ring torus R = 1, r = 0.35 (quartic ray intersection)", _torus,
          R=1.0, r=0.35, center=[0.0, 0.0, 0.0]),
    _spec("cylinder_capped", "cylinder closed by two planes (CSG: cylinder and slab, sharp rims)", _cylinder_capped,
          radius=0.6, height=1.6),
    _spec("cube_minus_sphere", "cube minus a sphere through its faces (CSG, sharp edges and creases)",
          _cube_minus_sphere, half=1.0, radius=1.25),
    _spec("metaball_blob", "blob of four Wyvill point metaballs", _metaball_blob,
          centers=[[-0.55, 0.0, 0.0], [0.55, 0.05, 0.0], [0.0, 0.6, 0.25], [0.05, -0.35, 0.55]],
          weights=[1.0, 1.0, 0.8, 0.7], threshold=0.3, radius=1.0, potential="wyvill"),
    _spec("superellipsoid", "rounded box |x|^4 + |y|^4 + |z|^3 = 1 (superquadric)", _superellipsoid,
          semi_axes=[1.0, 0.8, 0.6], exponents=[4.0, 4.0, 3.0]),
    _spec("ratioquadric", "ratio-ellipsoid with the pseudo-power g_3 (bulging towards a box)", _ratioquadric,
          semi_axes=[1.0, 0.8, 0.6], exponents=[3.0, 3.0, 3.0]),
    _spec("supertoroid", "square-ish ring of round section (supertoroid m = n = 4)", _supertoroid,
          semi_axes=[1.0, 1.0, 1.0], exponents=[4.0, 4.0, 2.0], q=0.25, r=2.0, d=1.0, e=0.3),
    _spec("thin_plate", "closed disc plate of constant thickness 0.05 with a rounded rim (CSG)", _thin_plate,
          radius=1.0, thickness=0.05),
    _spec("close_spheres", "shell between concentric spheres r = 1 and 0.9: two close sheets (CSG)",
          _close_spheres, radius=1.0, gap=0.1),
    _spec("linked_tori", "two interlocked tori (instances in a CSG union)", _linked_tori, R=1.0, r=0.25),
)})


def _key(name) -> str:
    if not isinstance(name, str):
        raise TypeError(f"name must be a shape name (str), got {type(name).__name__}")
    key = name.strip().lower().replace("-", "_")
    if key not in SHAPES:
        raise ValueError(f"unknown shape {name!r}; known shapes: {', '.join(SHAPES)}")
    return key


def shape_names() -> list[str]:
    """Names of the built-in shapes, in registry order."""
    return list(SHAPES)


def shape_params(name: str, **params) -> dict:
    """The full parameter set of shape `name`: its defaults updated by `params` (JSON-serialisable).

    Raises
    ------
    ValueError
        If `name` is unknown (the message lists the known ones).
    TypeError
        If a parameter is not one the shape takes (the message lists them).
    """
    spec = SHAPES[_key(name)]
    extra = sorted(set(params) - set(spec.defaults))
    if extra:
        raise TypeError(f"shape {spec.name!r} has no parameter {extra[0]!r}; it takes: {', '.join(spec.defaults)}")
    out = {k: _plain(v) for k, v in spec.defaults.items()}
    out.update({k: _plain(v) for k, v in params.items()})
    return out


def get_shape(name: str, **params) -> Field:
    """Build the Field of the named shape (f < 0 inside, gradient outward).

    Parameters
    ----------
    name : str
        A key of `SHAPES` (case-insensitive; "-" is read as "_").
    **params
        Overrides of the shape's defaults (see ``SHAPES[name].defaults``).

    Returns
    -------
    Field

    Raises
    ------
    ValueError
        If `name` is unknown or a parameter value is out of range.
    TypeError
        If a parameter is not one the shape takes.
    """
    spec = SHAPES[_key(name)]
    return spec.build(**shape_params(spec.name, **params))


def describe_shapes() -> str:
    """One line per shape, ``name  description``, for help texts."""
    width = max(len(n) for n in SHAPES)
    return "\n".join(f"  {s.name:<{width}}  {s.description}" for s in SHAPES.values())


def _plain(v):
    """Parameters as plain JSON values: tuples and arrays become lists, numpy scalars Python numbers."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v
