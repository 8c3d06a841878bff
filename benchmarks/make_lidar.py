"""Synthetic ground-truth clouds for the scale-out benchmark: a LiDAR-like terrain tile and a scanned closed part.

Both generators return ``(cloud, truth)`` with close to the asked-for number of
points (exactly that many unless the scan falls short, which it should not by
more than a few per cent) for any size from 1e5 to a few 1e7:

- `lidar_scene`: an 80 m x 80 m tile (metres, z up, ground level z = 0) of
  gently undulating ground with seven buildings (gable and hip roofs, a shed,
  an L-shaped block, a domed silo, a tall block and a flat roof ringed by a
  thin parapet) and four trees, scanned from eight stations;
- `closed_scan`: the registry shape ``cube_minus_sphere`` (a CSG part with
  sharp edges and concave spherical creases; unit-less, half side 1) scanned
  from eight orbit viewpoints.

``truth`` is the exact surface as a `reconstruction.fields.Field` (f < 0
inside), which is what `reconstruction.metrics` takes as the reference ``b``:
``evaluate(mesh, truth, tau=...)`` or ``f_score(mesh, truth, tau)``. The
cloud also keeps the noise-free hits in ``cloud.meta["surface_points"]`` (the
*seen* part of the truth; see "Scoring the terrain tile" below).

How the clouds are made
-----------------------
Every point is a `reconstruction.scanner.scan` measurement: a pinhole range
scan of the Field, first hit per pixel, the true normal flipped towards the
scanner, Gaussian range noise along the ray. The geometry is only quadrics
(pairs of planes, cylinders, spheres, ellipsoids) combined by `Union`,
`Intersection` and `Difference`, so every ray has an exact analytic first hit
(metaballs and superquadrics have none and are ray-marched: the registry's
metaball blob scans about 10x slower per ray than the closed part here).

- **Stations.** The scanner has no spinning LiDAR head; the nearest thing is a
  panorama of pinhole tiles around a station: bands of at most 45 degrees of
  elevation, each cut into azimuth tiles of at most 45 degrees, 3 % overlap so
  that no direction is missed (where tiles overlap the density doubles, up to
  4x at a few corners and ~2x in the steep band under an elevated station,
  like the overlap of neighbouring real scans; the pinhole makes a tile's
  corners up to 1.4x denser than its centre). Six tripod stations stand 1.8 m above
  flat ground among the buildings (elevations -55 to +45 degrees). Two
  elevated stations (a mast or a drone, 25 m up, -80 to -20 degrees) are
  added because no station a few metres up sees a roof, and the parapet only
  tests thin sheets if its inner face and the roof inside it are sampled.
- **Density.** All stations share one angular step (radians per pixel at a
  tile's centre), sized from a coarse noise-free pilot of the same tiles (about
  40 000 rays in one `Field.intersect` call): each tile's hit fraction at the
  pilot step predicts its hits at any step, the step is solved for 4 % more
  hits than asked for, and a random subset of exactly `n_points` is kept (a
  dropout, as in `scan`). Density falls off with range and grazing angle as
  in a real scan; nothing models that separately.
- **Spacing-relative features.** The *sample spacing* h is the median
  nearest-neighbour distance of the whole cloud, and h_roof that of the roof
  inside the parapet (about 3 h: only the elevated stations see it), both
  predicted from the pilot, since they scale with the angular step (at 1e5
  and 3e5 points h came out 4-5 % above its prediction, h_roof 15-20 %
  below). The range noise is sigma = 0.2 h of the prediction; the parapet is
  1.5 predicted h_roof thick (1.75 measured), so it stays 1-2 spacings of its
  own sampling at any size (about 5 h of the global figure). Both follow
  `n_points` (``meta["noise"]``, ``meta["parapet_thickness"]``); everything
  else in the scene is fixed, and `seed` drives only the noise and the subset.
- **Cost and batches.** Each tile of up to ``MAX_RAYS`` pixels is one `scan`
  call. `scan` casts a whole image at once, so a bigger tile (the closed part's
  views past ~1.5e6 points) is cast in blocks of rows with the same
  measurement model: the very rays of `reconstruction.raycast.Camera` for that
  view, the same hit test, normal flip and noise. A CSG scene casts every ray
  through every part; the scene's parts and groups are wrapped in `Culled`,
  which skips the rays that miss a part's bounding box (same surface, about 3x
  cheaper rays). On the shared 2-core development machine the tile cost
  ~25 us a ray (1e5 points in ~8 s, 3e5 in ~11 s), the closed part ~6 us
  (3e5 points in ~5 s); 3e7 points of the tile need ~4.4e7 rays, roughly
  20 min at that rate.
- **Memory.** The final arrays are 80 bytes a point (points, normals,
  noise-free hits, station index) and exist twice while the subset is drawn; a batch adds ~1 kB a ray (the CSG interval sweeps),
  at most ``MAX_RAYS`` rays. The PointCloud adds its viewpoints (24 B a point)
  and `write_cloud` builds the PLY body in memory three times (48 B a point
  each), so 3e7 points peak at roughly 250 B a point, ~7.5 GB.

Open terrain
------------
A scanner's Field must be closed, so the ground is a solid slab (z from -6 to
0 over the tile) united with two flattened ellipsoids (hills up to 1.2 m, slopes
below 8 degrees, a shallow crease where they meet the plane) minus a third (a
0.6 m deep ditch). Buildings reach 1 m into the ground, so their walls meet the
terrain in a sharp crease and their insides are part of one solid. The
tile's sides and bottom are part of the truth but no station sees them
(tripods are inside the tile, looking out; its sides face outwards).

Scoring the terrain tile
------------------------
``evaluate(mesh, truth)`` samples the *whole* closed surface of the truth
(marching cubes at ``field_resolution`` cells over the 80 m tile, then projected
onto the exact surface). Precision (mesh near the truth) is meaningful as it
is. Recall is not: the tile's bottom (as large as its top), sides, roofs the
elevated stations miss, back yards in shadow and the insides of the parapet
well's far corners are truth nobody scanned. Use the precision from the Field
and the recall from the noise-free hits::

    from reconstruction.metrics import f_score
    P = f_score(mesh, truth, tau).precision
    seen = cloud.meta["surface_points"][::k]          # a subsample of the seen truth
    R = f_score(mesh, seen, tau).recall               # exact distances to the mesh
    F = 2 * P * R / (P + R)

(`visible_f_score` does exactly that; precision uses the Newton foot of each
mesh sample, so the Field's marching-cubes resolution, which misses a parapet
thinner than a cell, only seeds the search.) For the closed part the whole
surface is seen up to small shadows, and ``evaluate(mesh, truth)`` applies
directly, as in the accuracy tests; its default tau (0.5 % of the diagonal)
is 0.017 there but 0.57 m on the tile, so pass tau (a few spacings) there.

Usage (from the repository root)::

    .venv/bin/python benchmarks/make_lidar.py --kind lidar --points 1000000 --out /tmp/tile.ply
    .venv/bin/python benchmarks/make_lidar.py --kind closed --points 300000 --out /tmp/part.ply --seed 3

The CLI writes a binary PLY (x, y, z, nx, ny, nz as doubles; `write_cloud`), a
JSON sidecar next to it (``FILE.json``: the generator's arguments and measured
figures; for ``closed`` also ``shape`` and ``params``, so
``benchmarks/bench_reconstruct.py --clouds FILE.ply`` finds the truth), and
prints the point count, the bounding box, the median nearest-neighbour spacing
(of 100 000 random points to their nearest neighbour in the whole cloud) and
the seconds taken.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from typing import NamedTuple

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# Imported by plain name from this folder, like the other benchmarks (see bench_reconstruct.py).
for _p in (HERE, ROOT):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from reconstruction.cloud import PointCloud  # noqa: E402
from reconstruction.fields import AABB, Difference, Field, Hits, Intersection, Intervals, Quadric, Union  # noqa: E402
from reconstruction.fields import ellipsoid, sphere  # noqa: E402
from reconstruction.fields.quadrics import slab_window  # noqa: E402
from reconstruction.scanner import orbit_viewpoints, scan  # noqa: E402

__all__ = ["lidar_scene", "closed_scan", "lidar_field", "closed_field", "visible_f_score", "median_spacing",
           "main"]

#: Most rays one `scan` call (or one block of a bigger tile) may cast.
MAX_RAYS = 1 << 19
#: Range noise and parapet thickness, in units of the predicted sample spacing h.
NOISE_SPACINGS = 0.2
PARAPET_SPACINGS = 1.5
#: Hits asked of the scan beyond `n_points`; the surplus is dropped at random.
OVERSHOOT = 1.04
#: Largest tile of a station's panorama (degrees) and the overlap of neighbouring tiles.
TILE_DEG = 45.0
TILE_OVERLAP = 0.03
#: Pilot scan: about this many rays in all, and at least `PILOT_PIXELS` pixels up every tile.
PILOT_RAYS = 40_000
PILOT_PIXELS = 12
#: Batches of fewer rays than this are scanned with one numba thread (see `_numba_threads`).
SMALL_BATCH = 1 << 16
#: The closed part: a registry shape, so a JSON sidecar ``{"shape", "params"}`` rebuilds it.
CLOSED_SHAPE = "cube_minus_sphere"


# ---------------------------------------------------------------- geometry (metres, z up)

class Culled(Field):
    """`field` itself, with its ray queries skipped for the rays that miss its bounds.

    A CSG node answers every ray it is asked about through every child (each
    quadric's roots, then an interval sweep per node), even where the ray
    passes metres away from the part: the terrain tile's 67 quadrics cost
    about 75 us per ray that way. The intervals of a CSG tree of clipped quadrics lie
    within its bounds, so a ray that misses them (padded by 1e-6 of the
    diagonal) has no span and no hit, and the wrapper returns that without
    asking the child; the rest go to the child unchanged. Values, gradients,
    bounds, bands and step sizes are the child's: the surface is the same
    Field, only cheaper to ray-cast (about 3x for the terrain tile; the
    point queries, gradients at the hits included, are not culled).
    """

    def __init__(self, field: Field) -> None:
        if not isinstance(field, Field):
            raise TypeError(f"field must be a Field, got {type(field).__name__}")
        self.field = field
        self.bounds = field.bounds
        self.lipschitz = field.lipschitz
        self._pad = self.bounds.padded(1e-6 * self.bounds.diagonal)

    def __repr__(self) -> str:
        return f"Culled({self.field!r})"

    @property
    def band(self):
        return self.field.band

    def narrow_band(self, resolution: int):
        return self.field.narrow_band(resolution)

    @property
    def ray_step(self) -> float:
        return self.field.ray_step

    def _value(self, p):
        return self.field.value(p)

    def _gradient(self, p):
        return self.field.gradient(p)

    def _live(self, o, d, t_min, t_max) -> np.ndarray:
        tn, tf = slab_window(o, d, self._pad)  # numba's slab test (parallel), as the quadrics clip
        return np.flatnonzero((tf >= np.maximum(tn, t_min)) & (tn <= t_max))

    def _intervals(self, o, d, t_min, t_max) -> Intervals:
        live = self._live(o, d, t_min, t_max)
        if live.size == o.shape[0]:
            return self.field._intervals(o, d, t_min, t_max)
        if live.size == 0:
            return Intervals.empty(o.shape[0])
        iv = self.field._intervals(o[live], d[live], t_min, t_max)
        start = np.full((o.shape[0], iv.start.shape[1]), np.inf)
        end = np.full_like(start, np.inf)
        start[live], end[live] = iv.start, iv.end
        return Intervals(start, end)

    def _intersect(self, o, d, t_min, t_max) -> Hits:
        live = self._live(o, d, t_min, t_max)
        t = np.full(o.shape[0], np.inf)
        n = np.full(o.shape, np.nan)
        if live.size:
            hits = self.field._intersect(o[live], d[live], t_min, t_max)
            t[live], n[live] = hits.t, hits.normal
        return Hits(t, n)


def _aabb(lo, hi) -> AABB:
    return AABB(np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))


def _slab(normal, centre: float, half: float, bounds: AABB) -> Quadric:
    """The solid |n . x - centre| <= half (n = normal normalised) as the quadric (n . x - centre)^2 - half^2.

    A pair of parallel planes 2 half apart, clipped by `bounds` (the degenerate
    quadric of `reconstruction.shapes`, in any direction).
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    q = np.zeros((4, 4))
    q[:3, :3] = np.outer(n, n)
    q[:3, 3] = q[3, :3] = -centre * n
    q[3, 3] = centre * centre - half * half
    return Quadric(q, bounds=bounds)


def _box_slabs(lo, hi) -> list[Quadric]:
    """The three axis slabs whose intersection is the box [lo, hi] (sharp edges), each clipped by the box."""
    box = _aabb(lo, hi)
    c, h = box.center, 0.5 * box.size
    return [_slab(np.eye(3)[k], float(c[k]), float(h[k]), box) for k in range(3)]


def _box(lo, hi) -> Field:
    return Intersection(*_box_slabs(lo, hi))


def _below(normal, level: float, bounds: AABB) -> Quadric:
    """The half-space normal . x <= level within `bounds`: a slab whose far face lies beyond the box."""
    n = np.asarray(normal, dtype=np.float64)
    norm = float(np.linalg.norm(n))
    thick = bounds.diagonal
    return _slab(n / norm, level / norm - thick, thick, bounds)


def _vertical_cylinder(cx: float, cy: float, r: float, z0: float, z1: float) -> Field:
    """Solid cylinder of radius r about the vertical line (cx, cy), from z0 to z1 (flat caps)."""
    box = _aabb((cx - r, cy - r, z0), (cx + r, cy + r, z1))
    q = np.diag([1.0, 1.0, 0.0, 0.0])
    q[0, 3] = q[3, 0] = -cx
    q[1, 3] = q[3, 1] = -cy
    q[3, 3] = cx * cx + cy * cy - r * r
    return Intersection(Quadric(q, bounds=box), _slab((0.0, 0.0, 1.0), 0.5 * (z0 + z1), 0.5 * (z1 - z0), box))


def _parapet_block(x0, x1, y0, y1, roof, height, thickness, base=-1.0) -> Field:
    """Flat-roofed block whose roof at z = `roof` is ringed by a parapet `height` high and `thickness` thick.

    The parapet's outer faces are the walls; the well inside it is a box carved
    from the roof up, so the parapet is a thin wall with two close faces.
    """
    top = roof + height
    well = _box((x0 + thickness, y0 + thickness, roof), (x1 - thickness, y1 - thickness, top + 1.0))
    return Difference(_box((x0, y0, base), (x1, y1, top)), well)


def _pitched_house(x0, x1, y0, y1, eaves, ridge, *, hip: bool = False, axis: int = 0, base=-1.0) -> Field:
    """House with walls up to `eaves` and a roof up to `ridge` (metres).

    Gable roof (``hip=False``): two planes meeting in a ridge along `axis`
    (0: x, 1: y), the gable ends are the box walls. Hip roof: two more planes of
    the same pitch over the short ends.
    """
    lo, hi = np.array([x0, y0, base]), np.array([x1, y1, ridge])
    box = _aabb(lo, hi)
    across = 1 - axis  # the horizontal axis the roof slopes along
    half = 0.5 * (hi[across] - lo[across])
    mid = 0.5 * (hi[across] + lo[across])
    slope = (ridge - eaves) / half
    planes = []
    for sign in (-1.0, 1.0):  # z + sign * slope * (u - mid) <= ridge
        n = np.zeros(3)
        n[2], n[across] = 1.0, sign * slope
        planes.append(_below(n, ridge + sign * slope * mid, box))
    if hip:
        run = (ridge - eaves) / slope
        a, b = lo[axis] + run, hi[axis] - run  # the ridge's ends
        for sign, end in ((1.0, b), (-1.0, a)):  # z + sign * slope * (v - end) <= ridge
            n = np.zeros(3)
            n[2], n[axis] = 1.0, sign * slope
            planes.append(_below(n, ridge + sign * slope * end, box))
    return Intersection(*_box_slabs(lo, hi), *planes)


def _tree(x: float, y: float) -> Field:
    """A tree: an ellipsoid crown 4.4 m wide from z = 2.4 to 7.6 on a trunk 0.5 m thick."""
    return Union(ellipsoid((2.2, 2.2, 2.6), (x, y, 5.0)), _vertical_cylinder(x, y, 0.25, -0.5, 3.5))


#: Half side of the terrain tile (m) and its scan stations: (x, y, z) and the elevation range (degrees).
TILE_HALF = 40.0
STATIONS = (
    # Tripods, 1.8 m above flat ground, among the buildings.
    ((0.0, -10.0, 1.8), (-55.0, 45.0)),
    ((2.0, 13.0, 1.8), (-55.0, 45.0)),
    ((-11.0, 0.0, 1.8), (-55.0, 45.0)),
    ((10.0, 0.0, 1.8), (-55.0, 45.0)),
    ((-5.0, -22.0, 1.8), (-55.0, 45.0)),
    ((25.0, -6.0, 1.8), (-55.0, 45.0)),
    # Elevated (a mast or a drone): the only ones that see roofs and the parapet's inner face.
    ((-16.0, 16.0, 25.0), (-80.0, -20.0)),
    ((22.0, 2.0, 25.0), (-80.0, -20.0)),
)


def lidar_field(parapet_thickness: float = 0.3) -> Field:
    """The terrain tile as one closed Field (metres, z up, ground level z = 0, f < 0 inside).

    Parameters
    ----------
    parapet_thickness : float, default 0.3
        Thickness (m) of the 1 m high parapet on the flat roof (z = 6) of the
        central block x in [-8, 8], y in [-6, 6]; > 0 and < 6. `lidar_scene`
        sets it to 1.5 sample spacings (``cloud.meta["parapet_thickness"]``).

    Returns
    -------
    Field
        ``Union(ground, buildings, trees)``, bounds about [-40, 40]^2 x [-6, 14].
        Every part is a quadric CSG (analytic ray hits): slabs, planes,
        cylinders, spheres and ellipsoids.
    """
    t = float(parapet_thickness)
    if not 0.0 < t < 6.0:
        raise ValueError(f"parapet_thickness must be in (0, 6) m, got {parapet_thickness!r}")
    L = TILE_HALF
    C = Culled  # every part and group is culled by its bounds (see `Culled`): same surface, 10x cheaper rays
    # Ground: a 6 m slab under the whole tile, two low hills (flattened ellipsoids whose caps rise
    # 1.0 and 1.2 m above z = 0) and a ditch 0.6 m deep carved by a third.
    ground = Difference(
        Union(_box((-L, -L, -6.0), (L, L, 0.0)),
              C(ellipsoid((14.0, 10.0, 3.0), (-24.0, 22.0, -2.0))),
              C(ellipsoid((13.0, 8.0, 3.5), (26.0, -30.0, -2.3)))),
        C(ellipsoid((14.0, 3.0, 1.0), (-22.0, -10.0, 0.4))))
    central = Union(
        C(_parapet_block(-8.0, 8.0, -6.0, 6.0, 6.0, 1.0, t)),                     # flat roof + thin parapet
        C(_pitched_house(12.0, 24.0, 6.0, 14.0, 3.0, 6.5)),                         # gable, ridge along x
        C(_pitched_house(-26.0, -14.0, -1.0, 7.0, 3.5, 6.0, hip=True)),             # hip roof
        C(_box((10.0, -20.0, -1.0), (18.0, -10.0, 14.0))))                          # tall flat block
    outer = Union(
        C(Union(_box((-22.0, -30.0, -1.0), (-10.0, -25.0, 4.5)),                    # L-shaped block, two wings
                _box((-22.0, -30.0, -1.0), (-17.0, -18.0, 4.5)))),
        C(Union(_vertical_cylinder(30.0, 22.0, 3.0, -1.0, 9.0), sphere(3.0, (30.0, 22.0, 9.0)))),  # domed silo
        C(_pitched_house(-3.0, 3.0, 20.0, 27.0, 2.5, 4.0, axis=1)))                 # shed, ridge along y
    trees = Union(*(C(_tree(x, y)) for x, y in ((3.0, -16.0), (-12.0, 14.0), (30.0, 5.0), (-32.0, 2.0))))
    return Union(ground, C(central), C(outer), C(trees))


def closed_field() -> Field:
    """The closed part of `closed_scan`: the registry shape ``cube_minus_sphere`` (half side 1, sphere radius 1.25)."""
    from reconstruction.shapes import get_shape

    return get_shape(CLOSED_SHAPE)


# ---------------------------------------------------------------- views and scanning

class _View(NamedTuple):
    """One pinhole tile: `eye`, unit `forward`, vertical half-angle tangent `ty`, horizontal `tx`, station index."""

    eye: np.ndarray
    forward: np.ndarray
    ty: float
    tx: float
    station: int


def _panorama(eye, elevations, station: int) -> list[_View]:
    """Pinhole tiles covering all azimuths and the elevation range (degrees) seen from `eye`.

    Bands of at most `TILE_DEG` of elevation; each band is cut into A tiles of
    360 / A degrees of azimuth, A chosen from the circle's length at the band
    edge nearest the horizon. A tile pitched by p whose half-width tangent is tx
    covers azimuths within atan(tx / (cos p - y sin p)) of its centre on image
    row y, so tx is set from the worst row and widened by `TILE_OVERLAP`.
    """
    e_lo, e_hi = elevations
    bands = max(1, math.ceil((e_hi - e_lo) / TILE_DEG - 1e-9))
    edges = np.linspace(e_lo, e_hi, bands + 1)
    views = []
    for b, (e1, e2) in enumerate(zip(edges[:-1], edges[1:])):
        p = math.radians(0.5 * (e1 + e2))
        ty = math.tan(math.radians(0.5 * (e2 - e1) * (1.0 + TILE_OVERLAP)))
        near = 0.0 if e1 <= 0.0 <= e2 else min(abs(e1), abs(e2))
        count = max(3, math.ceil(360.0 * math.cos(math.radians(near)) / TILE_DEG - 1e-9))
        tx = math.tan(math.pi / count * (1.0 + TILE_OVERLAP)) * (math.cos(p) + ty * abs(math.sin(p)))
        az0 = 0.5 * (b % 2) * 2.0 * math.pi / count  # stagger the seams of neighbouring bands
        for a in range(count):
            phi = az0 + 2.0 * math.pi * a / count
            fwd = np.array([math.cos(p) * math.cos(phi), math.cos(p) * math.sin(phi), math.sin(p)])
            views.append(_View(np.asarray(eye, dtype=np.float64), fwd, ty, tx, station))
    return views


def _grid(view: _View, step: float) -> tuple[int, int]:
    """(width, height) of the pixel grid that covers `view` at `step` radians per pixel (at the centre):
    height = ceil(2 ty / step), the width making the horizontal reach >= tx."""
    h = max(2, math.ceil(2.0 * view.ty / step))
    return max(2, math.ceil(h * view.tx / view.ty)), h


def _pixels(view: _View, step: float) -> int:
    w, h = _grid(view, step)
    return w * h


def _up(forward: np.ndarray) -> np.ndarray:
    """The image up hint `scan` uses: +z, or +y for a view within 2.6 degrees of vertical."""
    return np.array([0.0, 1.0, 0.0]) if abs(forward[2]) > 0.999 else np.array([0.0, 0.0, 1.0])


def _fov(view: _View) -> float:
    return math.degrees(2.0 * math.atan(view.ty))


@contextlib.contextmanager
def _numba_threads(rays: int):
    """One numba thread for a small batch: a parallel kernel launch costs ~10 us on an idle machine but
    up to 5 ms on a loaded one, and a CSG scan launches ~100 of them whatever the batch size."""
    if rays >= SMALL_BATCH:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _scan_view(field: Field, view: _View, step: float, noise: float, rng):
    """Scan one tile at `step` radians per pixel; yields (points, normals, noise-free hits) per batch.

    A grid of at most `MAX_RAYS` pixels is one `scan` call. A bigger one is
    cast in blocks of rows with `scan`'s own measurement model, because `scan`
    casts a whole image at once: the rays of ``reconstruction.raycast.Camera``
    (same eye, target, up rule, fov and grid, so the very rays of one `scan`
    call), the first hit with a finite normal, the normal flipped to face the
    scanner, Gaussian range noise along the ray.
    """
    from reconstruction.raycast import Camera

    w, h = _grid(view, step)
    fov = _fov(view)
    target = view.eye + view.forward
    if w * h <= MAX_RAYS:
        with _numba_threads(w * h):
            c = scan(field, view.eye[None], width=w, height=h, fov=fov, target=target, noise=noise, rng=rng)
        yield c.points, c.normals, c.meta["surface_points"]
        return
    right, up, forward = Camera(view.eye, target, _up(view.forward), fov, w, h).basis()
    tan = math.tan(math.radians(fov) / 2.0)
    x = (2.0 * (np.arange(w) + 0.5) / w - 1.0) * tan * w / h  # as Camera.rays, a block of rows at a time
    rows = max(1, MAX_RAYS // w)
    for i0 in range(0, h, rows):
        y = (1.0 - 2.0 * (np.arange(i0, min(h, i0 + rows)) + 0.5) / h) * tan
        d = (forward + x[None, :, None] * right + y[:, None, None] * up).reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        hits = field.intersect(np.broadcast_to(view.eye, d.shape), d)
        hit = np.flatnonzero(np.isfinite(hits.t) & np.isfinite(hits.normal).all(axis=1))
        t, dh = hits.t[hit], d[hit]
        nn = hits.normal[hit]
        nn = np.where((np.einsum("ij,ij->i", nn, dh) > 0)[:, None], -nn, nn)
        surface = view.eye + t[:, None] * dh
        if noise > 0:
            t = t + noise * rng.standard_normal(t.size)
        yield view.eye + t[:, None] * dh, nn, surface


class _Scan(NamedTuple):
    """Hits in tile order: noisy `points`, true `normals` (facing the scanner), noise-free `surface`
    points, `station` index (N,) int64, the number of `rays` cast and the hits `per_view` (tile)."""

    points: np.ndarray
    normals: np.ndarray
    surface: np.ndarray
    station: np.ndarray
    rays: int
    per_view: np.ndarray


def _scan_all(field: Field, views: list[_View], step: float, noise: float, seed: int) -> _Scan:
    """Every tile at `step`, each with its own generator spawned from `seed` (so a tile's noise does not
    depend on the others); arrays concatenated once at the end."""
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(views))]
    pts, nrm, srf, sta = [], [], [], []
    rays = 0
    per_view = np.zeros(len(views), dtype=np.int64)
    for i, (v, g) in enumerate(zip(views, rngs)):
        rays += _pixels(v, step)
        for p, nn, sp in _scan_view(field, v, step, noise, g):
            pts.append(p)
            nrm.append(nn)
            srf.append(sp)
            sta.append(np.full(p.shape[0], v.station, dtype=np.int64))
            per_view[i] += p.shape[0]
    def cat(xs, shape):  # join one array's batches and free them, so only one array is ever held twice
        out = np.concatenate(xs) if xs else np.empty(shape)
        xs.clear()
        return out

    return _Scan(cat(pts, (0, 3)), cat(nrm, (0, 3)), cat(srf, (0, 3)), cat(sta, (0,)).astype(np.int64, copy=False), rays,
                 per_view)


def _pilot(field: Field, views: list[_View], step: float) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free hits of every tile at the coarse `step`: (hits per tile, hit points).

    The rays are the ones `scan` would cast (`reconstruction.raycast.Camera`
    with scan's up rule, one pixel grid per tile), all tiles in one
    `field.intersect` call: a few hundred `scan` calls of a few hundred rays
    would cost more in per-call overhead than in rays.
    """
    from reconstruction.raycast import Camera

    os_, ds, owner = [], [], []
    for i, v in enumerate(views):
        w, h = _grid(v, step)
        o, d = Camera(v.eye, v.eye + v.forward, _up(v.forward), _fov(v), w, h).rays()
        os_.append(o)
        ds.append(d)
        owner.append(np.full(o.shape[0], i, dtype=np.int64))
    o, d, owner = np.concatenate(os_), np.concatenate(ds), np.concatenate(owner)
    hits = field.intersect(o, d)
    ok = np.isfinite(hits.t) & np.isfinite(hits.normal).all(axis=1)  # scan's test for a measurement
    return np.bincount(owner[ok], minlength=len(views)), o[ok] + hits.t[ok, None] * d[ok]


def _solve_step(views: list[_View], fractions: np.ndarray, target: float, step0: float) -> float:
    """The angular step at which the tiles' predicted hits (fraction x pixels) reach `target`.

    Hits scale as 1 / step^2 up to the rounding of the pixel grids; a few
    fixed-point steps on that law, then shrink until the target is reached.
    """
    predict = lambda s: float(sum(f * _pixels(v, s) for v, f in zip(views, fractions)))  # noqa: E731
    step = step0
    for _ in range(6):
        step *= math.sqrt(predict(step) / target)
    while predict(step) < target:  # the rounding can leave it a hair short
        step *= 0.995
    return step


def _keep(scanned: _Scan, n: int, rng) -> _Scan:
    """Exactly `n` of the hits at random (all of them if there are fewer), in scan order."""
    m = scanned.points.shape[0]
    if m <= n:
        return scanned
    pick = np.sort(rng.choice(m, size=n, replace=False))
    return scanned._replace(points=scanned.points[pick], normals=scanned.normals[pick],
                            surface=scanned.surface[pick], station=scanned.station[pick])


def median_spacing(points: np.ndarray, *, sample: int = 100_000, rng=0) -> float:
    """Median distance from `sample` random points to their nearest other point of the whole cloud.

    Querying a subsample against the full cloud (not the subsample against
    itself) keeps the figure the cloud's own spacing at any size; the k-d tree
    of the whole cloud costs about 1 s per million points.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 2:
        return float("nan")
    g = np.random.default_rng(rng)
    q = p[g.choice(p.shape[0], size=min(sample, p.shape[0]), replace=False)]
    tree = cKDTree(p, balanced_tree=False, compact_nodes=False)
    d, _ = tree.query(q, k=2, workers=-1)
    return float(np.median(d[:, 1]))


def _generate(build, views: list[_View], n_points: int, seed: int, *, local=None):
    """Pilot, sizing, spacing-relative features and the final scan; returns (scan, field, info).

    `build(info)` makes the Field from the sizing figures (None: the pilot's
    nominal scene); `local(points) -> mask` picks the pilot points whose
    spacing is predicted as ``info["predicted_local_spacing"]`` next to the
    global ``info["predicted_spacing"]``.
    """
    n = int(n_points)
    if n < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points!r}")
    nominal = build(None)
    # Pilot step: ~PILOT_RAYS rays over all tiles (a tile spans 2 tx x 2 ty in tangent units), so the
    # spacing measured on its hits is past the small-sample regime, and >= PILOT_PIXELS rows a tile.
    step0 = min(min(2.0 * v.ty for v in views) / PILOT_PIXELS,
                math.sqrt(sum(4.0 * v.tx * v.ty for v in views) / PILOT_RAYS))
    # The pilot: each tile's hit fraction, and the spacing, which scales with the step
    # (spacing ~ range x step / cos(incidence)).
    per_view, pilot = _pilot(nominal, views, step0)
    fractions = per_view / np.array([_pixels(v, step0) for v in views], dtype=np.float64)
    step = _solve_step(views, fractions, OVERSHOOT * n, step0)
    ratio = step / step0
    h = median_spacing(pilot, rng=0) * ratio
    info = {"angular_step_deg": math.degrees(step), "predicted_spacing": h, "noise": NOISE_SPACINGS * h,
            "pilot_points": int(pilot.shape[0]), "tiles": len(views)}
    if local is not None:
        from scipy.spatial import cKDTree

        sel = local(pilot)
        if sel.sum() > 1:
            d, _ = cKDTree(pilot).query(pilot[sel], k=2)
            info["predicted_local_spacing"] = float(np.median(d[:, 1])) * ratio
    field = build(info)
    scanned = _scan_all(field, views, step, info["noise"], seed)
    info["rays"] = scanned.rays
    info["hits"] = int(scanned.points.shape[0])
    return _keep(scanned, n, np.random.default_rng([seed, n])), field, info


def _cloud(scanned: _Scan, eyes: np.ndarray, meta: dict) -> PointCloud:
    meta = dict(meta, viewpoint_index=scanned.station, scanner_positions=eyes, surface_points=scanned.surface)
    return PointCloud(scanned.points, scanned.normals, viewpoints=eyes[scanned.station], meta=meta)


# ---------------------------------------------------------------- the generators

def lidar_scene(n_points: int, seed: int = 0) -> tuple[PointCloud, Field]:
    """A LiDAR-like terrain tile of about `n_points` points and its exact surface.

    Parameters
    ----------
    n_points : int
        Points wanted (>= 1; 1e5 to 3e7 is the intended range). The cloud has
        exactly this many unless the scan falls short (by a few per cent at
        most).
    seed : int, default 0
        Seeds the range noise and the random subset; the scene itself is fixed
        up to the parapet thickness, which follows `n_points`.

    Returns
    -------
    cloud : PointCloud
        ``points`` (N, 3) in metres, ordered by tile; ``normals`` the true unit
        normals at the noise-free hits, facing the scanner; ``viewpoints`` the
        station of each point. ``meta``: ``viewpoint_index`` (N,) station
        index, ``scanner_positions`` (8, 3), ``surface_points`` (N, 3) the
        noise-free hits, ``noise`` (sigma of the range noise, m),
        ``predicted_spacing`` h (m), ``parapet_thickness`` (m),
        ``angular_step_deg``, ``rays``, ``hits`` (before the subset), ``tiles``.
    truth : Field
        ``lidar_field(meta["parapet_thickness"])``: the closed scene (see the
        module docstring for scoring against it).
    """
    views = [v for i, (eye, el) in enumerate(STATIONS) for v in _panorama(eye, el, i)]

    def parapet(info) -> float:
        """1.5 spacings of the roof inside the parapet (the global spacing if the pilot saw no roof)."""
        return PARAPET_SPACINGS * info.get("predicted_local_spacing", info["predicted_spacing"])

    def build(info):
        return lidar_field(0.3 if info is None else parapet(info))

    def roof(p):  # the pilot's hits on the roof inside the parapet, away from its walls
        return (np.abs(p[:, 0]) < 7.0) & (np.abs(p[:, 1]) < 5.0) & (np.abs(p[:, 2] - 6.0) < 0.01)

    scanned, field, info = _generate(build, views, n_points, seed, local=roof)
    info["parapet_thickness"] = parapet(info)
    eyes = np.array([s[0] for s in STATIONS], dtype=np.float64)
    meta = dict(info, sampler="make_lidar.lidar_scene", seed=seed, n_requested=int(n_points))
    return _cloud(scanned, eyes, meta), field


def closed_scan(n_points: int, seed: int = 0) -> tuple[PointCloud, Field]:
    """A closed CSG part scanned from 8 orbit viewpoints, about `n_points` points, and its exact surface.

    The part is `closed_field` (``cube_minus_sphere``: cube of half side 1
    minus a sphere of radius 1.25, unit-less). Four viewpoints look from 35
    degrees above, four from 35 below (staggered by 45 degrees), at 1.5 times the
    bounding-box diagonal with a 40-degree square field of view, as the
    ``scan`` clouds of ``bench_reconstruct.py``; range noise 0.2 of the
    predicted spacing.

    Parameters
    ----------
    n_points, seed
        As for `lidar_scene` (the part does not depend on `n_points`).

    Returns
    -------
    cloud : PointCloud
        As for `lidar_scene` (``viewpoint_index`` is the orbit view; no parapet).
    truth : Field
        The part; ``reconstruction.metrics.evaluate(mesh, truth)`` scores a mesh of it.
    """
    field = closed_field()
    eyes = np.concatenate([orbit_viewpoints(field.bounds, 4, elevation=35.0),
                           orbit_viewpoints(field.bounds, 4, elevation=-35.0, azimuth0=45.0)])
    ty = math.tan(math.radians(20.0))
    views = []
    for i, e in enumerate(eyes):
        fwd = field.bounds.center - e
        views.append(_View(e, fwd / np.linalg.norm(fwd), ty, ty, i))
    scanned, field, info = _generate(lambda info: field, views, n_points, seed)
    meta = dict(info, sampler="make_lidar.closed_scan", seed=seed, n_requested=int(n_points), shape=CLOSED_SHAPE)
    return _cloud(scanned, eyes, meta), field


def visible_f_score(mesh, cloud: PointCloud, truth: Field, tau: float, *, n_samples: int = 200_000, rng=0,
                    field_resolution: int = 128):
    """F-score of `mesh` with precision against the exact `truth` and recall against the *seen* surface.

    Precision is ``f_score(mesh, truth, tau).precision`` (mesh samples to the
    exact surface, Newton feet); recall is ``f_score(mesh, seen, tau).recall``
    with ``seen`` a random subset of `n_samples` of ``cloud.meta["surface_points"]``
    (the noise-free hits; exact distances to the mesh). Unscanned truth (the
    tile's bottom and sides, shadows) then does not count as missed.

    Returns
    -------
    reconstruction.metrics.FScore
    """
    from reconstruction.metrics import FScore, f_score

    seen = np.asarray(cloud.meta["surface_points"])
    g = np.random.default_rng(rng)
    if seen.shape[0] > n_samples:
        seen = seen[g.choice(seen.shape[0], size=n_samples, replace=False)]
    p = f_score(mesh, truth, tau, n_samples=n_samples, rng=rng, field_resolution=field_resolution).precision
    r = f_score(mesh, seen, tau, n_samples=n_samples, rng=rng).recall
    return FScore(2 * p * r / (p + r) if p + r > 0 else 0.0, p, r)


# ---------------------------------------------------------------- CLI

def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kind", choices=("lidar", "closed"), required=True, help="terrain tile or closed part")
    ap.add_argument("--points", type=int, required=True, help="points wanted (1e5 to 3e7)")
    ap.add_argument("--out", required=True, help="output .ply (binary); a .json sidecar is written next to it")
    ap.add_argument("--seed", type=int, default=0, help="noise and subset seed (default 0)")
    ap.add_argument("--no-sidecar", action="store_true", help="do not write FILE.json")
    args = ap.parse_args(argv)
    if not args.out.lower().endswith(".ply"):
        ap.error("--out must end in .ply")
    if args.points < 1:
        ap.error("--points must be >= 1")

    from reconstruction.io import write_cloud

    t0 = time.perf_counter()
    make = lidar_scene if args.kind == "lidar" else closed_scan
    cloud, _ = make(args.points, seed=args.seed)
    t_gen = time.perf_counter() - t0
    write_cloud(cloud, args.out)
    t_write = time.perf_counter() - t0 - t_gen
    spacing = median_spacing(cloud.points, rng=args.seed)
    lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
    total = time.perf_counter() - t0
    print(f"points   {len(cloud)} (asked {args.points}; {cloud.meta['hits']} hits of {cloud.meta['rays']} rays)")
    print(f"bbox     lo {np.array2string(lo, precision=4)}  hi {np.array2string(hi, precision=4)}")
    print(f"spacing  {spacing:.6g} (median nearest-neighbour distance; predicted "
          f"{cloud.meta['predicted_spacing']:.6g}, noise sigma {cloud.meta['noise']:.4g})")
    if "parapet_thickness" in cloud.meta:
        print(f"parapet  {cloud.meta['parapet_thickness']:.4g} m thick (spacing on the roof inside it: predicted "
              f"{cloud.meta.get('predicted_local_spacing', float('nan')):.4g} m)")
    print(f"seconds  {total:.2f} (generate {t_gen:.2f}, write {t_write:.2f}, spacing {total - t_gen - t_write:.2f})")
    if not args.no_sidecar:
        skip = {"viewpoint_index", "surface_points"}
        record = {k: _plain(v) for k, v in cloud.meta.items() if k not in skip}
        record.update(generator="benchmarks/make_lidar.py", kind=args.kind, n_points=len(cloud),
                      spacing=spacing, spacing_rule="median nearest-neighbour distance (100000 random points)",
                      bbox=[lo.tolist(), hi.tolist()], seconds=total,
                      points_per_view=np.bincount(cloud.meta["viewpoint_index"],
                                                  minlength=len(cloud.meta["scanner_positions"])).tolist())
        if args.kind == "closed":
            from reconstruction.shapes import shape_params

            record["params"] = shape_params(CLOSED_SHAPE)
        else:
            record["truth"] = f"lidar_field(parapet_thickness={cloud.meta['parapet_thickness']!r})"
        with open(os.path.splitext(args.out)[0] + ".json", "w", encoding="utf-8") as fh:
            json.dump(record, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
