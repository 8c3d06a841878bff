"""Walls as thin as one sample spacing, against the exact surface (`shapes.thin_wall`).

A closed solid whose wall is 1-3 sample spacings thick (spacing = sqrt(area / points)),
sampled with noise of 10 % of the spacing, from positions only and with the true normals:
both faces must come out, apart and facing outward, with F at 0.5 % of the diagonal >= 0.99
from 1.25 spacings up and >= 0.95 at one spacing. What made this work: the noise estimate
tells two sheets from one noisy sheet (`bandwidth._sheet_rms`), the PCA normals of a
neighbourhood holding both faces come from the faces' own plane (`surface._sheet_normals`),
and an edge between two parallel sheets votes for opposite orientations
(`orientation._propagate_signs`).
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reconstruction.cloud import PointCloud
from reconstruction.metrics import evaluate
from reconstruction.pipeline import reconstruct
from reconstruction.sampling import field_surface_samples
from reconstruction.scanner import sample_surface
from reconstruction.shapes import thin_wall

N_POINTS = 20_000
NOISE = 0.1  # of the spacing

# Where the target is missed today (measured; strict: a fix shows up as XPASS): nowhere. Until
# the field ended at open rims (`MLSField.rim`) the box at every ratio and the tube at 1-2
# spacings missed: the surface flared past the sharp rims where a face is as narrow as the
# wall (box precision ~0.96). The box at 3 spacings (recall 0.978) passes since the box's
# clouds have points on its narrow sides (`shapes._box`). The tube at 1.25 spacings with true
# normals (F 0.98997: its narrow annular ends bulged, plain IMLS pulled up by the walls beside
# them) passes since the crease value is refitted (`mls.CREASE_ITERATIONS`): F 0.9943.
MISSES: dict = {}


def _cloud(kind: str, ratio: float, seed: int = 1):
    """(cloud with true normals, field, the spacing): thickness = ratio x sqrt(area / N_POINTS)."""
    t = 0.05
    for _ in range(3):  # the area depends a little on the thickness
        probe = sample_surface(thin_wall(kind, t), 2000, rng=seed, resolution=_res(t))
        t = ratio * np.sqrt(probe.meta["area"] / N_POINTS)
    field = thin_wall(kind, t)
    s = np.sqrt(probe.meta["area"] / N_POINTS)
    return sample_surface(field, N_POINTS, noise=NOISE * s, rng=seed, resolution=_res(t)), field, t


def _depth(field, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth of x inside the solid (< 0 outside) and the true normal at its nearest surface
    point: the distance to the tangent plane of the nearest of 400k exact surface samples.
    Not -f / |grad f|: that is a distance only near a smooth zero set, and inside a box (a max
    of three slabs) it measures to whichever slab wins the max, not to the nearest face."""
    s = field_surface_samples(field, 400_000, resolution=_res(t), rng=0)
    _, i = cKDTree(s.points).query(x, workers=-1)
    d = np.abs(np.einsum("ij,ij->i", x - s.points[i], s.normals[i]))
    return np.where(field.value(x) < 0, d, -d), s.normals[i]


def _res(t: float) -> int:
    return int(np.clip(8.0 / t, 128, 512))  # 4 cells across the wall


def _params(kinds, ratios):
    for kind in kinds:
        for ratio in ratios:
            for given in (False, True):
                why = MISSES.get((kind, ratio, given))
                marks = [pytest.mark.xfail(strict=True, reason=why)] if why else []
                yield pytest.param(kind, ratio, given, marks=marks,
                                   id=f"{kind}-{ratio:g}-{'normals' if given else 'raw'}")


@pytest.mark.slow
@pytest.mark.parametrize("kind,ratio,given", list(_params(("plate", "spheres", "tube", "box"),
                                                          (1.0, 1.25, 1.5, 2.0, 3.0))))
def test_thin_walls_keep_both_faces(kind, ratio, given):
    cloud, field, t = _cloud(kind, ratio)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = reconstruct(cloud if given else PointCloud(cloud.points))
    m = evaluate(rec.mesh, field, n_samples=50_000)
    assert m["f_score"] >= (0.99 if ratio >= 1.25 else 0.95), m
    # Both faces, apart, outward: no merged middle sheet (a surface inside the wall, about
    # t / 2 from both faces; a flare past a rim lies outside the solid and is not one), and
    # the mesh normal along the true gradient on almost all of the area.
    mesh = rec.mesh
    c = np.array(mesh.triangles_center)  # a writable copy: a read-only array is another numba signature
    depth, normal = _depth(field, c, t)
    area = np.asarray(mesh.area_faces)
    assert area[depth > t / 4].sum() < 0.01 * mesh.area, area[depth > t / 4].sum() / mesh.area
    agree = np.einsum("ij,ij->i", np.asarray(mesh.face_normals), normal) > 0
    assert area[agree].sum() >= 0.99 * mesh.area, area[agree].sum() / mesh.area
