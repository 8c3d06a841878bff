"""The weighted moving-least-squares (MLS) surface over a point cloud, with geodesic kernel distances.

For a query x with kernel weights w_i = theta(d(x, p_i) / h(x)):

    a(x) = sum w_i p_i / sum w_i
    B    = sum w_i (p_i - a)(p_i - a)^T
    n(x) = eigenvector of the smallest eigenvalue of B, oriented like sum w_i n_i
    f(x) = n(x) . (x - a(x))        (f < 0 inside, f > 0 outside)

and, where the oriented normals n_i of the neighbours disagree (R = |sum w_i n_i| / sum w_i
below CREASE_HI: the two faces of a sharp crease), blended towards the implicit MLS value
sum w_i n_i . (x - p_i) / sum w_i, which keeps a sharp wedge from growing a fin along its
bisector, and refitted with the neighbours whose normals lie across the mean normal down-weighted
(robust IMLS's normal term, CREASE_ITERATIONS), which keeps the narrow end of a thin wall from
bulging; where the neighbours form two faces, the value is the larger of the two faces' at a
convex crease and the smaller at a concave one (SHARP_ITERATIONS), which keeps the edge sharp
(geodesic distance only: the Euclidean baseline stays the classic fit).

The distance d is geodesic (Klein & Zachmann 2004): through a proximity graph
over the points, blended along the graph edge that passes closest to x, so that
points of another sheet (the far side of a thin plate, the other wall of a
narrow gap) get no weight even when they are Euclidean-close. `distance=
"euclidean"` is the classic MLS kept as the baseline.

Hot loops (bounded Dijkstra neighbourhoods, the per-query fit) are numba
kernels, parallel over sources / queries. They are written here by hand
because no maintained library evaluates an MLS fit with graph distances.
"""
from __future__ import annotations

from functools import cached_property

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from ._validate import as_points, choice
from .cloud import PointCloud
from .fields.base import AABB, Band, Field, Occupancy
from .knn import own_knn
from .linalg3 import smallest_eigvec
from .neighbourhoods import Neighbourhoods

__all__ = ["MLSField", "KERNEL_CODES", "SUPPORT", "kernel_weight", "PointGrid", "rim_directions"]

#: The kernels by name (`reconstruction.params.KERNELS`) and the code the numba kernels switch on.
KERNEL_CODES = {"gauss": 0, "cubic": 1, "tricube": 2, "wendland": 3}
#: Kernel support in units of h: compact kernels vanish beyond d = h; the Gaussian is cut at 2.5 h
#: (weight e^-6.25 = 0.002 there).
SUPPORT = {"gauss": 2.5, "cubic": 1.0, "tricube": 1.0, "wendland": 1.0}
#: From this many queries `MLSField.evaluate` sorts them by grid cell first, unless at least
#: COHERENT_RUNS of consecutive queries already share a cell (Morton order of 1M queries
#: near a 100k-point sphere: 0.27; random order: 2e-6).
SORT_MIN_QUERIES = 50_000
COHERENT_RUNS = 0.1
#: The narrow band (`MLSField.narrow_band`) reaches GAP_FACTOR x a point's distance to its
#: GAP_NEIGHBOUR-th nearest, plus a cell diagonal ...
GAP_FACTOR = 1.0
GAP_NEIGHBOUR = 6
#: ... of at most GAP_CAP x the median such distance (the rim of a scan's occlusion hole has
#: one-sided, far neighbours: it would mesh the MLS extrapolation into the hole).
GAP_CAP = 2.0
#: Where the neighbours' oriented normals disagree, R = |sum w_i n_i| / sum w_i < CREASE_HI (the
#: two faces of an acute crease: R = 0.32 for equal weights on a 37 degree wedge, 0.71 on a
#: 90 degree edge, about 0.9 a spacing or two off it), the value blends towards the IMLS one,
#: sum w_i n_i . (x - p_i) / sum w_i (Kolluri 2008), fully below CREASE_LO (smoothstep between).
#: The plane of a neighbourhood that holds both faces of a sharp wedge contains the wedge's
#: bisector (a fin past the rim); each point's own tangent plane says that the rim is outside
#: both faces. CREASE_HI 0.6 -> 0.95 (the queries near 90 degree edges and on the flanks of the
#: knife rims blended too) on cube_minus_sphere: fin area 0.85 -> 0.71 %, precision near creases
#: 0.9904 -> 0.9924, at the 37 degree rims 0.9891 -> 0.9927, F 0.9909 -> 0.9931, Hausdorff
#: 0.063 -> 0.066 (`benchmarks/bench_creases.py`); the smooth sample clouds the same to 4
#: digits, the noise-free plate's Chamfer 0.00037 -> 0.00031; the CLI 1.05x on that cloud.
CREASE_LO = 0.35
CREASE_HI = 0.95
#: ... and that IMLS value is refitted CREASE_ITERATIONS times with each neighbour's weight
#: times exp(-(1 - (g . n_i)^2) / CREASE_SIGMA^2), g the previous fit's mean normal (the normal
#: term of robust implicit MLS, Oztireli, Guennebaud and Gross 2009, on the normal's line); the
#: value is the larger of the two: the refit may take material away, never add it. Where the
#: neighbours are a narrow face between two walls at 90 degrees (the end of a thin wall, the
#: walls' normals cancelling in the mean), plain IMLS inflates the face by w_walls / w_face x
#: half the wall's thickness (up to 1.8 thicknesses past a tube's end one spacing thick); the
#: walls keep exp(-4) = 1.8 % of their weight in the refit, and the bulge goes. On the line,
#: not oriented (RIMLS's |g - n_i|^2): the two faces of a thin wall, opposite, whose mean normal
#: points anywhere, keep their weights (oriented, it picked one at random: 1.2 % of a tube's
#: area one spacing thick faced inward). Only the value, the normal stays the plain mean's:
#: returning the refit's normal cost the knife rims of cube_minus_sphere their precision
#: (0.988 -> 0.984 with the max, 0.966 without; `benchmarks/bench_creases.py`).
CREASE_ITERATIONS = 3
#: Convex and concave creases are sharp (`_mls_eval`): within the crease blend, the neighbours that
#: the refit leaves out (off its normal's line) are refitted on their own line SHARP_ITERATIONS
#: times: the other face. Only points on a face count for it: a graph neighbour's normal, or one of
#: their SHEET_NEIGHBOURS nearest points', lies within acos(SHARP_SUPPORT_COS) = 20 degrees of
#: theirs (`MLSField.face_support`). The graph alone left out a sparsely sampled face next to a
#: dense one: on the 8-view scan of cube_minus_sphere the cavity, seen at grazing angles near the
#: lower knife rims, has points whose graph neighbours all lie on the dense cube face, so the cavity
#: counted neither as the other face nor as the other sheet (`SHEET_COS`), and the face's plane went
#: on into the cavity past the rim: with the nearest points too, the scan's fin area 0.069 -> 0.013
#: % (42 -> 8 of 200k samples), precision near the creases 0.9993 -> 0.9999, F 0.9997 -> 0.9998
#: (`benchmarks/bench_creases.py --scan`); the noise-free part and sphere_outliers (random normals
#: on its outliers) the same. Where that face holds over SHARP_SHARE_LO of the weight (fully from
#: SHARP_SHARE_HI), its normal's line is more than acos(SHARP_COS_HI) off the first's (fully from
#: acos(SHARP_COS_LO)) and each face's centroid lies on the same side of the other's plane, the
#: value moves to the larger of the two faces' IMLS values where that side is inside (a convex edge:
#: the solid is the intersection of the two half-spaces) and to the smaller where it is outside
#: (concave: their union). At a 90 degree edge the query's nearest point lies on one face and its
#: neighbours weigh the other face less: the blended value was the first face's plane continued past
#: the edge, a blister 1-3 tau high along it (issue 11 section 3). The face and same-side tests keep
#: stray points from acting as a face: the outliers of sphere_outliers.ply carry random normals, and
#: without the tests they opened pockets inside the sphere (Hausdorff 0.0092 -> 0.053; with the
#: same-side test alone 0.021). An effective-count test ((sum w)^2 / sum w^2 >= 1.5) in place of the
#: face test did that too but also refused the other face where one point of it lay next to the edge
#: and the rest farther (fin area 0.19 % against 0.06 %). With `normals.crease_normals`, on
#: cube_minus_sphere from positions only: fin area 0.71 -> 0.06 %, precision near the creases 0.9924
#: -> 0.9992 (`benchmarks/bench_creases.py`). The two values are the faces' own refitted IMLS values
#: where the refit has settled on one face (the resultant of its weighted normals over
#: SHARP_SETTLED_LO of their weight, fully from SHARP_SETTLED_HI; short of that its plane lies
#: between the faces and the blend's value stays): the blend's plain-fit part (the plane through
#: both faces' centroid) had the field at +0.6 tau on the cube's edges (median), a rounded edge, and
#: the larger of the blend and the second face kept it; with the faces' own values it is +0.01 tau
#: (`tests/test_mls.py::test_a_convex_edge_is_not_rounded`). At a corner the third face then counts
#: too (the points off both lines, refitted on their own line, bending the same way), or the two
#: faces' planes went on past it: cube_minus_sphere's recall 0.9968 -> 0.9991, Chamfer 0.00103 ->
#: 0.00053 (`benchmarks/bench_sample_accuracy.py`).
SHARP_ITERATIONS = 2
SHARP_SUPPORT_COS = 0.94
SHARP_SHARE_LO = 0.02
SHARP_SHARE_HI = 0.1
SHARP_COS_HI = 0.9
SHARP_COS_LO = 0.7
SHARP_SETTLED_LO = 0.9
SHARP_SETTLED_HI = 0.98
CREASE_SIGMA = 0.5
#: Two sheets near one query (`MLSField._two_sheets`). Where the graph keeps them apart (the
#: two faces of a knife-edge rim, whose normals are over 90 degrees apart like the two sides of
#: a thin wall) or one face is sampled sparsely next to an edge, a query takes the fit of its
#: nearest sample only, one face's, and that plane continued past the crease says "inside"
#: where the other face says "outside": marching cubes meshes the jump where the nearest sample
#: switches face (the fins 1-3 tau into cube_minus_sphere's cavity at its 37 degree rims, and
#: along a few of its edges). So where the nearest sample p has, among its SHEET_NEIGHBOURS
#: nearest points, some on a face (`face_support`) whose normals are more than acos(SHEET_COS)
#: = 72.5 degrees off p's, the nearest of those, q, is fitted too wherever q's tangent plane
#: says its value may win, and the value is the larger of the two where the faces diverge,
#: (p_q - p_p) . (n_q - n_p) > 0 (a convex crease or the two sides of a wall: the solid is
#: their intersection), the smaller where they converge (two close solids: their union), as the
#: sharp value does within one neighbourhood. On cube_minus_sphere, with the sharp value's
#: own-face values and third face (SHARP_ITERATIONS): fin area 0.070 -> 0.007 % (at -0.2, the
#: rims and walls alone, 0.018 %); 4 % of the polygonizer's queries fitted twice.
SHEET_COS = 0.3
SHEET_NEIGHBOURS = 16
#: ... and neither where (q - p) is within acos(SHEET_SIDE) of perpendicular to (n_q - n_p).
SHEET_SIDE = 0.1
#: The SHEET_CANDIDATES nearest such q are fitted, each in turn: the nearest one's neighbourhood can
#: hold p's face too, and its fit then blends both faces and keeps p's plane going past the edge
#: where the next one's has the right value (the fin at one of cube_minus_sphere's 90 degree edges;
#: on the 8-view scan, with the bound below: 12 fin samples with one, 1 with two) ...
SHEET_CANDIDATES = 2
#: ... and where p and the nearest q meet at a crease, their normals' lines more than
#: acos(OWN_FACE_LINE_COS) apart (not the two sides of a wall or a gap), the value is at least
#: p's own face's plane where the sheets diverge and at most where they converge (the solid is
#: the intersection of the faces' half-spaces at a convex crease, their union at a concave one);
#: the plane is p's tangent plane moved to the mean offset of p and its nearest points on its
#: face (`_other_sheet`). At a knife rim, 37 degrees, the sharp value is only partly on
#: (SHARP_COS_LO/HI) and a cavity point's fit blended the cube face's plane into its own: the
#: field near 0 a tau into the cavity. With the second candidate and this bound, the 8-view
#: scan: fin area 0.013 -> 0.0016 % (8 -> 1 of 200k samples), precision near the creases
#: 0.9999 -> 1.0, F 0.9998 -> 0.99995; cube_minus_sphere F 0.9994 -> 0.9997 (recall 0.9988 ->
#: 0.9993), fins 1 -> 2 samples (`benchmarks/bench_creases.py`); the thin walls 48 of 80 better,
#: 4 worse by at most 0.0004, the least F 0.981 -> 0.983 (`bench_thin_walls.py --noise 0,0.1
#: --no-peers`: their rims are 90 degree edges); cube_minus_sphere.ply with normals F 0.9997 ->
#: 1.0, thin_plate's Hausdorff 0.032 -> 0.025, linked_tori_scan4's precision 0.9984 -> 0.9981
#: (`bench_sample_accuracy.py`); the CLI 0.99-1.03x.
OWN_FACE_LINE_COS = 0.9
#: A field meshed on a grid (`MLSField.for_grid`) exists up to GRID_REACH voxels off each
#: point along its normal. A cell diagonal (sqrt 3) is the least a crossing cell's corner needs on dense data;
#: measured at resolution 64, sqrt 3 left 27 open edges on the torus, 2 closed it (and every
#: closed sample cloud), sqrt 3 + 1 also grew the surface into the occlusion holes of
#: linked_tori_scan4 (precision 0.957 against 0.997 at 2). The extra reach holds within a
#: point's own reach of its normal line only (off the sheet, not past its rim); half of that
#: left the torus open again at 64.
GRID_REACH = 2.0
#: Open boundaries (`MLSField.rim`): a point whose RIM_NEIGHBOURS nearest points within
#: RIM_SUPPORTS x its support radius, projected on its tangent plane, leave an angular gap
#: wider than RIM_GAP is on a rim (a straight rim: 180 degrees), and the field ends RIM_OFFSET x
#: the local nearest-neighbour distance past it, along the gap's bisector. Within one support,
#: the densest points of torus, ellipsoid_density and superellipsoid had 6-11 gaps over 150
#: degrees, and their meshes holes; within 1.5 or 2 supports no point of the closed sample
#: clouds has one (`tests/test_rims.py`). A tile's halo holds 4 supports (`tiles.HALO_SUPPORTS`).
RIM_NEIGHBOURS = 32
RIM_SUPPORTS = 2.0
RIM_GAP = np.deg2rad(150.0)
RIM_OFFSET = 1.0
#: A rim point stays one only where at least RIM_CHAIN other rim points lie among its
#: RIM_NEIGHBOURS nearest (within the same radius): an open boundary is a line of them, a
#: sampling void inside the surface gives a lone one. A noisy 100k-point sphere had one void
#: 5 nearest-point distances across whose edge point saw a 151 degree gap among its 32
#: nearest, its only rim point: the field ended there and the mesh had a hole of 16 edges.
RIM_CHAIN = 2
#: ... where the normals of those RIM_NEIGHBOURS all lie within acos(RIM_SMOOTH_COS) of its
#: own. Without this, 89 lone rim points along cube_minus_sphere's edges and 22 of the thin
#: plate's 26 went (measured).
RIM_SMOOTH_COS = 0.866


# --------------------------------------------------------------------------- kernels

@nb.njit(cache=True, nogil=True, inline="always")
def _theta(u, kind):
    """Kernel theta(u) for u = d / h >= 0 (lecture formulas); 0 beyond the support."""
    if kind == 0:
        if u >= 2.5:
            return 0.0
        return np.exp(-u * u)
    if u >= 1.0:
        return 0.0
    if kind == 1:
        return 2.0 * u * u * u - 3.0 * u * u + 1.0
    if kind == 2:
        c = 1.0 - u * u * u
        return c * c * c
    c = 1.0 - u
    return c * c * c * c * (4.0 * u + 1.0)


@nb.njit(cache=True, nogil=True, parallel=True)
def _theta_many(u, kind):
    out = np.empty(u.shape[0])
    for i in nb.prange(u.shape[0]):
        out[i] = _theta(u[i], kind)
    return out


def kernel_weight(d, h, *, kernel: str = "wendland") -> np.ndarray:
    """theta(d / h) for distances `d` (any shape) and bandwidth `h`; see `KERNEL_CODES`.

    gauss e^{-(d/h)^2} (cut at 2.5 h), cubic 2(d/h)^3 - 3(d/h)^2 + 1, tricube
    (1 - |d/h|^3)^3, wendland (1 - d/h)^4 (4 d/h + 1); compact ones are 0 for d > h.
    """
    kind = KERNEL_CODES[choice(kernel, name="kernel", allowed=KERNEL_CODES)]
    d = np.asarray(d, dtype=np.float64)
    u = np.abs(d / h).ravel()
    return _theta_many(u, kind).reshape(d.shape)


# --------------------------------------------------------------------------- neighbourhoods


# --------------------------------------------------------------------------- graph preparation


# --------------------------------------------------------------------------- the query kernel


@nb.njit(cache=True, nogil=True, inline="always")
def _merge_step(u, v, e1, e2, lidx, ldist, L):
    """One step of the merge-join of two index-sorted neighbour lists (p1*'s at u < e1, p2*'s
    at v < e2): (j, d1, d2, u, v), a point in one list only getting the other distance through
    the edge of length L (triangle bound)."""
    if v >= e2 or (u < e1 and lidx[u] < lidx[v]):
        return lidx[u], ldist[u], ldist[u] + L, u + 1, v
    if u >= e1 or lidx[v] < lidx[u]:
        return lidx[v], ldist[v] + L, ldist[v], u, v + 1
    return lidx[u], ldist[u], ldist[v], u + 1, v + 1


@nb.njit(cache=True, nogil=True, inline="always")
def _blended_distance(d1, d2, a, aL, bL, d0):
    """The geodesic distance from the query to a point d1 from p1* and d2 from p2*, blended
    along the edge at its foot a (see `_mls_eval`), from the offset d0, never negative."""
    dg = (1.0 - a) * (d1 + aL) + a * (d2 + bL) - d0
    return 0.0 if dg < 0.0 else dg


@nb.njit(cache=True, nogil=True, inline="always")
def _group_sums(P, N, M, S, lidx, ldist, s1, e1, s2, e2, L, a, aL, bL, d0, p1x, p1y, p1z, inv_h, kind,
                gx, gy, gz, ex, ey, ez, fx, fy, fz, inv_s2):
    """The IMLS sums of `_mls_eval`'s geodesic walk again over one group of the neighbours: each
    weight times exp(-(1 - (g . n_j)^2) inv_s2) (unless g = 0) and times
    1 - exp(-(1 - (e . n_j)^2) inv_s2) (unless e = 0; g, e unit), and the same for a second
    line f (unless f = 0). Returns (sum w, sum w n_j,
    sum w n_j . q_j, sum w q_j, sum w n_j n_j^T as xx, xy, xz, yy, yz, zz), q_j = p_j - p1; with e,
    only the points S marks as on a face (`MLSField.face_support`)."""
    sw = snx = sny = snz = snp = sqx = sqy = sqz = txx = txy = txz = tyy = tyz = tzz = 0.0
    use_g = gx != 0.0 or gy != 0.0 or gz != 0.0
    use_e = ex != 0.0 or ey != 0.0 or ez != 0.0
    use_f = fx != 0.0 or fy != 0.0 or fz != 0.0
    u, v = s1, s2
    while u < e1 or v < e2:
        j, d1, d2, u, v = _merge_step(u, v, e1, e2, lidx, ldist, L)
        dg = _blended_distance(d1, d2, a, aL, bL, d0)
        w = _theta(dg * inv_h, kind) * M[j]
        if w > 0.0:
            nx, ny, nz = N[j, 0], N[j, 1], N[j, 2]
            if use_g:
                c = gx * nx + gy * ny + gz * nz
                w *= np.exp(-(1.0 - c * c) * inv_s2)
            if use_e:
                c = ex * nx + ey * ny + ez * nz
                w *= (1.0 - np.exp(-(1.0 - c * c) * inv_s2)) * S[j]
                if use_f:
                    c = fx * nx + fy * ny + fz * nz
                    w *= 1.0 - np.exp(-(1.0 - c * c) * inv_s2)
            qx, qy, qz = P[j, 0] - p1x, P[j, 1] - p1y, P[j, 2] - p1z
            sw += w
            snx += w * nx
            sny += w * ny
            snz += w * nz
            snp += w * (nx * qx + ny * qy + nz * qz)
            sqx += w * qx
            sqy += w * qy
            sqz += w * qz
            txx += w * nx * nx
            txy += w * nx * ny
            txz += w * nx * nz
            tyy += w * ny * ny
            tyz += w * ny * nz
            tzz += w * nz * nz
    return sw, snx, sny, snz, snp, sqx, sqy, sqz, txx, txy, txz, tyy, tyz, tzz


@nb.njit(cache=True, nogil=True, inline="always")
def _normal_line(txx, txy, txz, tyy, tyz, tzz):
    """The principal line (unit, sign arbitrary) of sum w n n^T: the normals' common line,
    whichever way each faces (the two faces of a thin wall cancel in their mean)."""
    return smallest_eigvec(-txx, -txy, -txz, -tyy, -tyz, -tzz)


@nb.njit(cache=True, nogil=True, parallel=True)
def _mls_eval(X, nn, P, N, M, h, gptr, gidx, lptr, lidx, ldist, kind, reach, floor, rim_dir, rim_end,
              rim_pad, geodesic, S, out_f, out_n):
    """Evaluate the MLS value and fitted normal at queries X, given their nearest points `nn`
    (M: the points' masses, multiplying their kernel weights). NaN where the nearest point p
    is farther than its reach, unless the query lies within `floor` of p and within the
    reach of p's normal line (`MLSField.for_grid`), and where the query lies farther than
    rim_end[p] (inf off a rim) + rim_pad x |rim_dir[p]|_1 past p along rim_dir[p] (an open
    boundary, `MLSField.rim`)."""
    q_count = X.shape[0]
    for q in nb.prange(q_count):
        sw = sx = sy = sz = sxx = sxy = sxz = syy = syz = szz = snx = sny = snz = snp = 0.0
        i1 = nn[q]
        x0, x1, x2 = X[q, 0], X[q, 1], X[q, 2]
        p1x, p1y, p1z = P[i1, 0], P[i1, 1], P[i1, 2]
        dx, dy, dz = x0 - p1x, x1 - p1y, x2 - p1z
        r1 = np.sqrt(dx * dx + dy * dy + dz * dz)
        out = r1 > reach[i1]
        if out and r1 <= floor:
            # Off a dense sheet along its normal, not past its rim: the tangential offset.
            dn = dx * N[i1, 0] + dy * N[i1, 1] + dz * N[i1, 2]
            out = r1 * r1 - dn * dn > reach[i1] * reach[i1]
        if not out and rim_end[i1] < np.inf:
            bx, by, bz = rim_dir[i1, 0], rim_dir[i1, 1], rim_dir[i1, 2]
            out = dx * bx + dy * by + dz * bz > rim_end[i1] + rim_pad * (abs(bx) + abs(by) + abs(bz))
        if out:
            out_f[q] = np.nan
            out_n[q, 0] = np.nan
            out_n[q, 1] = np.nan
            out_n[q, 2] = np.nan
            continue
        # p2*: the graph neighbour of p1* whose edge passes closest to x; p0 the foot on it.
        i2 = i1
        a = 0.0
        best = np.inf
        L = 0.0
        for e in range(gptr[i1], gptr[i1 + 1]):
            j = gidx[e]
            ex, ey, ez = P[j, 0] - p1x, P[j, 1] - p1y, P[j, 2] - p1z
            ll = ex * ex + ey * ey + ez * ez
            if ll == 0.0:
                continue
            t = (dx * ex + dy * ey + dz * ez) / ll
            if t < 0.0:
                t = 0.0
            elif t > 1.0:
                t = 1.0
            fx, fy, fz = dx - t * ex, dy - t * ey, dz - t * ez
            dd = fx * fx + fy * fy + fz * fz
            if dd < best:
                best = dd
                i2 = j
                a = t
                L = np.sqrt(ll)
        hx = (1.0 - a) * h[i1] + a * h[i2]
        if hx <= 0.0:
            hx = h[i1] if h[i1] > 0 else 1e-12
        inv_h = 1.0 / hx
        # Merge-join of the two index-sorted lists; a point in only one list gets the other
        # distance through the edge (triangle bound d_G(p2, p) <= d_G(p1, p) + L). The
        # Euclidean kernel walks p1*'s list alone (it holds every point within 2x the support).
        s1, e1 = lptr[i1], lptr[i1 + 1]
        s2, e2 = lptr[i2], lptr[i2 + 1]
        if i2 == i1 or not geodesic:
            e2 = s2
        u, v = s1, s2
        aL = a * L
        bL = (1.0 - a) * L
        # Offset d0 = min(d_geo(x, p1), d_geo(x, p2)) (with d_G(p1, p2) <= L): the blend of two
        # paths over-counts the edge for the points near it; measuring the kernel from d0
        # gives a query between two samples the same support as one at a sample.
        d0 = min(aL * (3.0 - 2.0 * a), bL * (1.0 + 2.0 * a))
        while u < e1 or v < e2:
            j, d1, d2, u, v = _merge_step(u, v, e1, e2, lidx, ldist, L)
            qx, qy, qz = P[j, 0] - p1x, P[j, 1] - p1y, P[j, 2] - p1z
            if geodesic:
                dg = _blended_distance(d1, d2, a, aL, bL, d0)
            else:
                ex, ey, ez = qx - dx, qy - dy, qz - dz
                dg = np.sqrt(ex * ex + ey * ey + ez * ez)
            w = _theta(dg * inv_h, kind) * M[j]
            if w > 0.0:
                sw += w
                sx += w * qx
                sy += w * qy
                sz += w * qz
                sxx += w * qx * qx
                sxy += w * qx * qy
                sxz += w * qx * qz
                syy += w * qy * qy
                syz += w * qy * qz
                szz += w * qz * qz
                snx += w * N[j, 0]
                sny += w * N[j, 1]
                snz += w * N[j, 2]
                snp += w * (N[j, 0] * qx + N[j, 1] * qy + N[j, 2] * qz)
        if sw <= 0.0:
            out_f[q] = np.nan
            out_n[q, 0] = np.nan
            out_n[q, 1] = np.nan
            out_n[q, 2] = np.nan
            continue
        ax, ay, az = sx / sw, sy / sw, sz / sw
        b00 = sxx / sw - ax * ax
        b01 = sxy / sw - ax * ay
        b02 = sxz / sw - ax * az
        b11 = syy / sw - ay * ay
        b12 = syz / sw - ay * az
        b22 = szz / sw - az * az
        nx, ny, nz = smallest_eigvec(b00, b01, b02, b11, b12, b22)
        if nx * snx + ny * sny + nz * snz < 0.0:
            nx, ny, nz = -nx, -ny, -nz
        fq = nx * (dx - ax) + ny * (dy - ay) + nz * (dz - az)
        res = np.sqrt(snx * snx + sny * sny + snz * snz) / sw
        if geodesic and res < CREASE_HI:
            t = (CREASE_HI - res) / (CREASE_HI - CREASE_LO)
            if t > 1.0:
                t = 1.0
            t = t * t * (3.0 - 2.0 * t)
            fi = (snx * dx + sny * dy + snz * dz - snp) / sw
            fr = fi
            rw = rnx = rny = rnz = rnp = rqx = rqy = rqz = txx = txy = txz = tyy = tyz = tzz = 0.0
            inv_s2 = 1.0 / (CREASE_SIGMA * CREASE_SIGMA)
            mx, my, mz = snx / sw, sny / sw, snz / sw
            if res > 0.0:
                mx, my, mz = mx / res, my / res, mz / res
                # Robust refits: the neighbours weighted by their agreement with the last normal.
                gx, gy, gz = mx, my, mz
                for _ in range(CREASE_ITERATIONS):
                    (rw, rnx, rny, rnz, rnp, rqx, rqy, rqz, txx, txy, txz, tyy, tyz,
                     tzz) = _group_sums(P, N, M, S, lidx, ldist, s1, e1, s2, e2, L, a, aL, bL, d0, p1x, p1y, p1z,
                                        inv_h, kind, gx, gy, gz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, inv_s2)
                    ln = np.sqrt(rnx * rnx + rny * rny + rnz * rnz)
                    if rw <= 0.0 or ln <= 0.0:
                        break
                    fr = (rnx * dx + rny * dy + rnz * dz - rnp) / rw
                    gx, gy, gz = rnx / ln, rny / ln, rnz / ln
            if fr > fi:  # the refit only takes material away (see CREASE_ITERATIONS)
                fi = fr
            fq = (1.0 - t) * fq + t * fi
            nx, ny, nz = (1.0 - t) * nx + t * mx, (1.0 - t) * ny + t * my, (1.0 - t) * nz + t * mz
            ln = np.sqrt(nx * nx + ny * ny + nz * nz)
            if ln > 0.0:
                nx, ny, nz = nx / ln, ny / ln, nz / ln
            if rw > 0.0 and sw - rw > SHARP_SHARE_LO * sw:
                # The other face B: the neighbours off the refit's normal line, refitted on their
                # own line; then at a corner the third face C, off both lines. One walk site
                # for both (`_group_sums` is inlined).
                ax_, ay_, az_ = _normal_line(txx, txy, txz, tyy, tyz, tzz)
                bx_, by_, bz_ = 0.0, 0.0, 0.0
                fs = fq
                ub = 0.0
                convex = True
                for grp in range(2):
                    hx_, hy_, hz_ = 0.0, 0.0, 0.0
                    bw2 = bnx = bny = bnz = bnp = bqx = bqy = bqz = 0.0
                    for it in range(SHARP_ITERATIONS + 1):
                        (bw2, bnx, bny, bnz, bnp, bqx, bqy, bqz, uxx, uxy, uxz, uyy, uyz,
                         uzz) = _group_sums(P, N, M, S, lidx, ldist, s1, e1, s2, e2, L, a, aL, bL, d0, p1x, p1y,
                                            p1z, inv_h, kind, hx_, hy_, hz_, ax_, ay_, az_, bx_, by_, bz_, inv_s2)
                        if bw2 <= SHARP_SHARE_LO * sw:
                            break
                        hx_, hy_, hz_ = _normal_line(uxx, uxy, uxz, uyy, uyz, uzz)
                    if bw2 <= SHARP_SHARE_LO * sw:
                        break
                    fb = (bnx * dx + bny * dy + bnz * dz - bnp) / bw2
                    # Convex (each group's centroid inside the other's planes: the solid is their
                    # intersection, the value the larger) or concave (outside: the union, the
                    # smaller); neither (a stray point's plane) leaves the value alone, and a
                    # third face must bend the same way as the second.
                    kap = (rnx * bqx + rny * bqy + rnz * bqz) / bw2 - rnp
                    kbp = (bnx * rqx + bny * rqy + bnz * rqz) / rw - bnp
                    if kap * kbp <= 0.0 or (grp == 1 and (kap < 0.0) != convex):
                        break
                    u2 = (bw2 / sw - SHARP_SHARE_LO) / (SHARP_SHARE_HI - SHARP_SHARE_LO)
                    if u2 > 1.0:
                        u2 = 1.0
                    u2 = u2 * u2 * (3.0 - 2.0 * u2)
                    c3 = abs(ax_ * hx_ + ay_ * hy_ + az_ * hz_)
                    if grp == 1:
                        c3 = max(c3, abs(bx_ * hx_ + by_ * hy_ + bz_ * hz_))
                    u3 = (SHARP_COS_HI - c3) / (SHARP_COS_HI - SHARP_COS_LO)
                    if u3 < 0.0:
                        u3 = 0.0
                    elif u3 > 1.0:
                        u3 = 1.0
                    u2 *= u3 * u3 * (3.0 - 2.0 * u3)
                    if grp == 0:
                        # The two faces' own values, not the blend's (whose plain-fit part rounds
                        # the crease: the plane through the two faces' centroid), where the refit
                        # has settled on one face (its normals agree: SHARP_SETTLED_*); where it
                        # has not, its value is a plane between the faces, and the blend's stays.
                        convex = kap < 0.0
                        ua = (np.sqrt(rnx * rnx + rny * rny + rnz * rnz) / rw - SHARP_SETTLED_LO) / (
                            SHARP_SETTLED_HI - SHARP_SETTLED_LO)
                        if ua < 0.0:
                            ua = 0.0
                        elif ua > 1.0:
                            ua = 1.0
                        ua = ua * ua * (3.0 - 2.0 * ua)
                        fa = fq + ua * (fr - fq)
                        fs = max(fa, fb) if convex else min(fa, fb)
                        ub = u2
                        if u2 <= 0.0:
                            break
                        bx_, by_, bz_ = hx_, hy_, hz_
                    else:
                        fs += u2 * ((max(fs, fb) if convex else min(fs, fb)) - fs)
                if ub > 0.0:
                    fq += ub * (fs - fq)
        out_f[q] = fq
        out_n[q, 0] = nx
        out_n[q, 1] = ny
        out_n[q, 2] = nz


@nb.njit(cache=True, nogil=True, parallel=True)
def _supported(gptr, gidx, N, min_cos):
    """(N,) float 1.0 where a point has a graph neighbour whose normal's line is within
    acos(min_cos) of its own (it lies on a face), 0.0 where none has (a stray point)."""
    n = gptr.shape[0] - 1
    out = np.zeros(n)
    for i in nb.prange(n):
        for e in range(gptr[i], gptr[i + 1]):
            j = gidx[e]
            if abs(N[i, 0] * N[j, 0] + N[i, 1] * N[j, 1] + N[i, 2] * N[j, 2]) >= min_cos:
                out[i] = 1.0
                break
    return out


@nb.njit(cache=True, nogil=True)
def _other_sheet(own, nb_idx, P, N, max_cos, counts, out, face_cos, agree, plane_off):
    """Pass 1 (out empty): counts[r] = how many of nb_idx[r] (point own[r]'s nearest) have normals
    below max_cos against own[r]'s, agree[r] = 1.0 where one has its normal over face_cos (on the
    same face), and plane_off[r] the mean offset along own[r]'s normal of it and those on its
    face. Pass 2: those indices into out, each row at its offset counts[r] (the CSR offsets)."""
    fill = out.shape[0] > 0
    for r in range(nb_idx.shape[0]):
        i = own[r]
        c = counts[r] if fill else 0
        so = 0.0
        no = 1.0
        for col in range(nb_idx.shape[1]):
            j = nb_idx[r, col]
            if j < 0 or j >= N.shape[0] or j == i:
                continue
            d = N[i, 0] * N[j, 0] + N[i, 1] * N[j, 1] + N[i, 2] * N[j, 2]
            if d < max_cos:
                if fill:
                    out[c] = j
                    c += 1
                else:
                    counts[r] += 1
            elif not fill and d > face_cos:
                agree[r] = 1.0
                so += N[i, 0] * (P[j, 0] - P[i, 0]) + N[i, 1] * (P[j, 1] - P[i, 1]) + N[i, 2] * (P[j, 2] - P[i, 2])
                no += 1.0
        if not fill:
            plane_off[r] = so / no


@nb.njit(cache=True, nogil=True, parallel=True)
def _other_candidates(X, nn, f1, P, N, optr, oidx, side_tol, out):
    """For query q whose nearest point i = nn[q] has points on another sheet
    (oidx[optr[i]:optr[i + 1]]): out[q, c] = the c-th nearest of them (c < out.shape[1]), j,
    where the sheets diverge, (p_j - p_i) . (n_j - n_i) > side_tol |p_j - p_i| |n_j - n_i|, and
    p_j's tangent plane is above f1[q] at X[q] (the other fit may be the larger:
    `MLSField._two_sheets`), or where they converge and the plane is below f1[q]; -1 elsewhere.
    -2 - j for converging sheets, so out >= 0 means the larger value and out <= -2 the smaller."""
    m = out.shape[1]
    for q in nb.prange(X.shape[0]):
        for c in range(m):
            out[q, c] = -1
        i = nn[q]
        if optr[i + 1] == optr[i] or not np.isfinite(f1[q]):
            continue
        # the m nearest, by insertion into a short sorted list
        best = np.full(m, np.inf)
        near = np.full(m, -1, dtype=np.int64)
        for e in range(optr[i], optr[i + 1]):
            c = oidx[e]
            dx, dy, dz = X[q, 0] - P[c, 0], X[q, 1] - P[c, 1], X[q, 2] - P[c, 2]
            d = dx * dx + dy * dy + dz * dz
            s = m
            while s > 0 and d < best[s - 1]:
                s -= 1
            if s < m:
                for t in range(m - 1, s, -1):
                    best[t] = best[t - 1]
                    near[t] = near[t - 1]
                best[s] = d
                near[s] = c
        for c in range(m):
            j = near[c]
            if j < 0:
                break
            px, py, pz = P[j, 0] - P[i, 0], P[j, 1] - P[i, 1], P[j, 2] - P[i, 2]
            mx, my, mz = N[j, 0] - N[i, 0], N[j, 1] - N[i, 1], N[j, 2] - N[i, 2]
            side = px * mx + py * my + pz * mz
            tol = side_tol * np.sqrt((px * px + py * py + pz * pz) * (mx * mx + my * my + mz * mz))
            fp = N[j, 0] * (X[q, 0] - P[j, 0]) + N[j, 1] * (X[q, 1] - P[j, 1]) + N[j, 2] * (X[q, 2] - P[j, 2])
            if side > tol and fp > f1[q]:
                out[q, c] = j
            elif side < -tol and fp < f1[q]:
                out[q, c] = -2 - j


@nb.njit(cache=True, nogil=True, parallel=True)
def _own_face_bound(X, nn, f, nrm, P, N, S, off, optr, oidx, side_tol, max_line_cos):
    """Where query q's nearest point i = nn[q] lies on a face (S[i] > 0) and its nearest point on
    another sheet, j, meets it at a crease (their normals' lines more than acos(max_line_cos)
    apart; the sheets diverging or converging as in `_other_candidates`): f[q] at least i's face
    plane's value (its tangent plane moved by off[i]) at a convex crease, at most at a concave one."""
    for q in nb.prange(X.shape[0]):
        i = nn[q]
        if optr[i + 1] == optr[i] or S[i] <= 0.0 or not np.isfinite(f[q]):
            continue
        best = np.inf
        j = -1
        for e in range(optr[i], optr[i + 1]):
            c = oidx[e]
            dx, dy, dz = X[q, 0] - P[c, 0], X[q, 1] - P[c, 1], X[q, 2] - P[c, 2]
            d = dx * dx + dy * dy + dz * dz
            if d < best:
                best = d
                j = c
        if abs(N[i, 0] * N[j, 0] + N[i, 1] * N[j, 1] + N[i, 2] * N[j, 2]) >= max_line_cos:
            continue
        px, py, pz = P[j, 0] - P[i, 0], P[j, 1] - P[i, 1], P[j, 2] - P[i, 2]
        mx, my, mz = N[j, 0] - N[i, 0], N[j, 1] - N[i, 1], N[j, 2] - N[i, 2]
        side = px * mx + py * my + pz * mz
        tol = side_tol * np.sqrt((px * px + py * py + pz * pz) * (mx * mx + my * my + mz * mz))
        fp = N[i, 0] * (X[q, 0] - P[i, 0]) + N[i, 1] * (X[q, 1] - P[i, 1]) + N[i, 2] * (X[q, 2] - P[i, 2]) - off[i]
        if (side > tol and fp > f[q]) or (side < -tol and fp < f[q]):
            f[q] = fp
            nrm[q, 0] = N[i, 0]
            nrm[q, 1] = N[i, 1]
            nrm[q, 2] = N[i, 2]


@nb.njit(cache=True, nogil=True, parallel=True)
def _rim_directions(P, N, own, nb_idx, nb_dist, radius, spacing, gap_min, out_dir, out_tau):
    """For point i = own[r]: the widest angular gap between its neighbours nb_idx[r] within
    radius[i], projected on its tangent plane. Where it is wider than gap_min, out_dir[r] is
    the unit tangent along the gap's bisector and out_tau[r] the median of the neighbours'
    `spacing`; elsewhere out_tau[r] = inf and out_dir[r] = 0."""
    n = P.shape[0]
    m_rows, k = nb_idx.shape
    for r in nb.prange(m_rows):
        i = own[r]
        out_tau[r] = np.inf
        out_dir[r, 0] = 0.0
        out_dir[r, 1] = 0.0
        out_dir[r, 2] = 0.0
        nx, ny, nz = N[i, 0], N[i, 1], N[i, 2]
        if abs(nx) < 0.9:
            ux, uy, uz = 0.0, nz, -ny  # n x (1, 0, 0)
        else:
            ux, uy, uz = -nz, 0.0, nx  # n x (0, 1, 0)
        lu = np.sqrt(ux * ux + uy * uy + uz * uz)
        if lu == 0.0:
            continue
        ux, uy, uz = ux / lu, uy / lu, uz / lu
        vx, vy, vz = ny * uz - nz * uy, nz * ux - nx * uz, nx * uy - ny * ux
        ang = np.empty(k)
        sp = np.empty(k)
        m = 0
        for c in range(k):
            j = nb_idx[r, c]
            if j >= n or nb_dist[r, c] > radius[i]:
                break
            if j == i:
                continue
            qx, qy, qz = P[j, 0] - P[i, 0], P[j, 1] - P[i, 1], P[j, 2] - P[i, 2]
            tu = qx * ux + qy * uy + qz * uz
            tv = qx * vx + qy * vy + qz * vz
            if tu == 0.0 and tv == 0.0:
                continue
            ang[m] = np.arctan2(tv, tu)
            sp[m] = spacing[j]
            m += 1
        if m < 3:
            continue
        a = np.sort(ang[:m])
        best = a[0] + 2.0 * np.pi - a[m - 1]
        mid = a[m - 1] + 0.5 * best
        for c in range(1, m):
            g = a[c] - a[c - 1]
            if g > best:
                best = g
                mid = a[c - 1] + 0.5 * g
        if best > gap_min:
            cm, sm = np.cos(mid), np.sin(mid)
            out_dir[r, 0] = cm * ux + sm * vx
            out_dir[r, 1] = cm * uy + sm * vy
            out_dir[r, 2] = cm * uz + sm * vz
            out_tau[r] = np.median(sp[:m])


def rim_directions(points: np.ndarray, normals: np.ndarray, radius, *, tree: cKDTree | None = None,
                   k: int = RIM_NEIGHBOURS, gap: float = RIM_GAP, block: int = 200_000, on_block=None,
                   chain: int = RIM_CHAIN):
    """The open boundary of a sampled surface: (dir (N, 3), tau (N,)) of `_rim_directions`
    over each point's k nearest within `radius` (a field's: RIM_SUPPORTS supports), tau the median
    nearest-neighbour distance there; tau = inf off the rim.

    The neighbours are Euclidean, not the pruned graph's: across a sharp crease the graph is
    cut, and the other side of a thin wall, projected on the tangent plane, fills the gap
    (neither is a rim). The KD-tree is queried `block` points at a time (k + 1 columns);
    `on_block(start, idx)`, if given, sees each block's neighbour indices (nearest first, the
    point itself in column 0) for a second use of the same query (`MLSField.other_sheet`).
    A rim point with fewer than `chain` other rim points among its k nearest within
    `radius` is dropped (RIM_CHAIN: a void inside the surface, not a boundary)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    n = pts.shape[0]
    direction, tau = np.zeros((n, 3)), np.full(n, np.inf)
    if n < 4:
        return direction, tau
    tree = cKDTree(pts) if tree is None else tree
    k = int(min(k, n - 1))
    d1 = np.ascontiguousarray(own_knn(tree, pts, 2)[0][:, 1])
    nrm = np.ascontiguousarray(normals, dtype=np.float64)
    rad = np.empty(n)  # writable whatever `radius` is (numba types read-only arrays apart)
    rad[:] = radius
    found = []  # (rows, their neighbours, distances) of the rim points, for RIM_CHAIN
    for s in range(0, n, block):
        e = min(n, s + block)
        dist, idx = own_knn(tree, pts, k + 1, slice(s, e))
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        if on_block is not None:
            on_block(s, idx)
        _rim_directions(pts, nrm, np.arange(s, e, dtype=np.int64), idx,
                        np.ascontiguousarray(dist), rad, d1, float(gap), direction[s:e], tau[s:e])
        r = np.flatnonzero(np.isfinite(tau[s:e]))
        found.append((s + r, idx[r], dist[r]))
    if chain > 0:
        # RIM_CHAIN: an open boundary is a line of rim points; a lone one is a void inside
        # the surface, no rim.
        rim = np.isfinite(tau)
        cand = np.concatenate([f[0] for f in found])
        if cand.size:
            idx = np.concatenate([f[1] for f in found])
            dist = np.concatenate([f[2] for f in found])
            valid = (idx < n) & (dist <= rad[cand, None])
            near = np.minimum(idx, n - 1)
            others = np.count_nonzero(valid[:, 1:] & rim[near[:, 1:]], axis=1)
            # ... on one smooth sheet: at a crease or a knife edge lone rim points are what
            # keeps a fin from growing past the edge (RIM_SMOOTH_COS).
            cos = np.einsum("rkc,rc->rk", nrm[near], nrm[cand])
            smooth = np.where(valid, cos, 1.0).min(axis=1) >= RIM_SMOOTH_COS
            lone = cand[(others < chain) & smooth]
            tau[lone] = np.inf
            direction[lone] = 0.0
    return direction, tau


# --------------------------------------------------------------------------- nearest point

class PointGrid:
    """Uniform-grid index of points for bounded nearest-point queries (`nearest`).

    Every field evaluation starts with the nearest sample p1*. scipy's cKDTree answers it
    exactly but, called per marching-cubes brick (a few thousand queries) from worker
    threads, starts its own threads each time and took 40 % of the evaluation time at 100k
    points. The queries are grid nodes next to a surface sampled at a near-uniform
    spacing, which is a grid's best case: a cell of twice the median spacing holds a few
    points and the answer is found in the 27 cells around the query. Exact (ties aside).
    """

    #: Rings of cells searched around a query before it is left to the KD-tree.
    SHELLS = 3

    def __init__(self, points: np.ndarray, *, tree: cKDTree | None = None, max_cells: int = 8_000_000):
        p = np.ascontiguousarray(points, dtype=np.float64)
        n = p.shape[0]
        self.points = p
        if tree is not None:
            self.tree = tree
        d, _ = own_knn(self.tree, p, 2, None if n <= 20_000 else slice(None, None, n // 20_000))
        spacing = float(np.median(d[:, 1])) if n > 1 else 1.0
        lo, hi = p.min(axis=0), p.max(axis=0)
        ext = np.maximum(hi - lo, 1e-12)
        cell = max(2.0 * spacing, float(np.prod(ext) / max_cells) ** (1.0 / 3.0), 1e-12)
        dims = np.minimum(np.floor(ext / cell).astype(np.int64) + 1, 1 << 20)
        while int(np.prod(dims)) > max_cells:  # thin boxes: the volume bound above is not enough
            cell *= 1.25
            dims = np.floor(ext / cell).astype(np.int64) + 1
        q = np.minimum(((p - lo) / cell).astype(np.int64), dims - 1)
        cid = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
        self.order = np.argsort(cid, kind="stable").astype(np.int64)
        self.starts = np.zeros(int(np.prod(dims)) + 1, dtype=np.int64)
        np.cumsum(np.bincount(cid, minlength=int(np.prod(dims))), out=self.starts[1:])
        self.lo, self.cell, self.dims = lo.astype(np.float64), float(cell), dims

    def nearest(self, x: np.ndarray, reach: float) -> np.ndarray:
        """Index of the nearest point within `reach` of each row of `x`, or N where none is."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.empty(x.shape[0], dtype=np.int64)
        _grid_nearest(x, self.points, self.order, self.starts, self.lo, self.cell, self.dims, float(reach),
                      self.SHELLS, out)
        rest = np.flatnonzero(out < 0)
        if rest.size:
            # Farther than SHELLS cells from every point (inside a closed surface, off an
            # open one): a grid walks many empty cells there, the KD-tree does not.
            _, out[rest] = self.tree.query(x[rest], k=1, workers=-1, distance_upper_bound=reach)
        return out

    def cell_ids(self, x: np.ndarray) -> np.ndarray:
        """Linear index of the grid cell each row of x falls in (clipped to the grid)."""
        q = np.clip(((x - self.lo) / self.cell).astype(np.int64), 0, self.dims - 1)
        cid = (q[:, 0] * self.dims[1] + q[:, 1]) * self.dims[2] + q[:, 2]
        # int32 where it fits (always, with max_cells <= 2^31): it sorts 5x faster.
        return cid.astype(np.int32) if int(np.prod(self.dims)) < 2 ** 31 else cid

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.points)


@nb.njit(cache=True, nogil=True, inline="always")
def _scan_cell(x0, x1, x2, P, order, starts, cid, best, bi):
    for t in range(starts[cid], starts[cid + 1]):
        j = order[t]
        dx, dy, dz = P[j, 0] - x0, P[j, 1] - x1, P[j, 2] - x2
        dd = dx * dx + dy * dy + dz * dz
        if dd < best or (dd == best and j < bi):
            best = dd
            bi = j
    return best, bi


@nb.njit(cache=True, nogil=True, parallel=True)
def _grid_nearest(X, P, order, starts, lo, cell, dims, reach, shells, out):
    """out[q]: nearest point within reach, N if none, -1 if undecided after `shells` rings."""
    n = P.shape[0]
    d0, d1, d2 = dims[0], dims[1], dims[2]
    r_max = min(int(np.ceil(reach / cell)) + 1, shells)
    reach2 = reach * reach
    for q in nb.prange(X.shape[0]):
        x0, x1, x2 = X[q, 0], X[q, 1], X[q, 2]
        f0, f1, f2 = (x0 - lo[0]) / cell, (x1 - lo[1]) / cell, (x2 - lo[2]) / cell
        if not (np.isfinite(f0) and np.isfinite(f1) and np.isfinite(f2)):
            out[q] = n
            continue
        # The cell holding x (possibly outside the grid; its cells are then empty).
        c0 = int(np.floor(max(min(f0, d0 + r_max + 1.0), -r_max - 2.0)))
        c1 = int(np.floor(max(min(f1, d1 + r_max + 1.0), -r_max - 2.0)))
        c2 = int(np.floor(max(min(f2, d2 + r_max + 1.0), -r_max - 2.0)))
        # How far x lies inside its cell (0 when clamped outside the grid): every point outside
        # the (2r+1)^3 block around that cell is at least (r + m) cells from x.
        m = min(f0 - c0, c0 + 1.0 - f0, f1 - c1, c1 + 1.0 - f1, f2 - c2, c2 + 1.0 - f2)
        if m < 0.0:
            m = 0.0
        best = np.inf
        bi = n
        edge = 0.0
        for r in range(r_max + 1):
            for i in range(max(c0 - r, 0), min(c0 + r, d0 - 1) + 1):
                for j in range(max(c1 - r, 0), min(c1 + r, d1 - 1) + 1):
                    base = (i * d1 + j) * d2
                    if abs(i - c0) == r or abs(j - c1) == r:
                        for k in range(max(c2 - r, 0), min(c2 + r, d2 - 1) + 1):
                            best, bi = _scan_cell(x0, x1, x2, P, order, starts, base + k, best, bi)
                    else:
                        k = c2 - r
                        if 0 <= k < d2:
                            best, bi = _scan_cell(x0, x1, x2, P, order, starts, base + k, best, bi)
                        k = c2 + r
                        if r > 0 and 0 <= k < d2:
                            best, bi = _scan_cell(x0, x1, x2, P, order, starts, base + k, best, bi)
            edge = (r + m) * cell
            if best <= edge * edge or edge > reach:
                break
        if best < reach2 and best <= edge * edge:
            out[q] = bi
        elif edge > reach:
            out[q] = n
        else:
            out[q] = -1


# --------------------------------------------------------------------------- the Field

class MLSField(Field):
    """The weighted MLS surface of an oriented point cloud, as a Field: an immutable holder of
    what `reconstruction.surface.build_surface` computed.

    Do not construct it by hand: `build_surface(cloud, params)` is the one recipe (graph,
    normals, bandwidth, neighbour lists) and `surface.fit_surface` its last step for a graph
    and normals already at hand. The attributes below are read-only by convention.

    Attributes
    ----------
    cloud : PointCloud
        The points the surface is fitted to (the means, when the scan was decimated), with
        their oriented unit normals.
    points : (N, 3) float64
    point_normals : (N, 3) float64
    masses : (N,) float64
        Raw samples per point (1 unless decimated); they multiply the kernel weights.
    graph : (N, N) scipy.sparse CSR
        The proximity graph (edges across the surface pruned), data = edge lengths.
    lists : Neighbourhoods
        Every point's neighbours within `list_radius` (graph distance), ``lists.h`` the
        support radius R_i.
    h : (N,) float64
        Bandwidth per point; the support radius is ``h * support``.
    support : float
        The kernel's support in units of h (`SUPPORT`).
    kernel, distance : str
    params : ReconstructionParams
        The parameters the surface was built with (in the frame of `cloud`).
    stats : dict
        What the builder measured (noise ratio, support counts, points dropped...).

    Notes
    -----
    Automatic bandwidth (`reconstruction.bandwidth`): the support radius R_i of point i is
    its shortest-path distance through the graph to its n_i-th nearest point, so the
    kernel always covers about that many samples whatever the local density. For compact
    kernels h_i = R_i; for the Gaussian h_i = R_i / 2.5. At a query, h(x) = (1 - a) h_p1 +
    a h_p2 with the blend a of the geodesic distance.

    Geodesic distance (DESIGN.md): p1 = nearest point of x, p2 = the graph
    neighbour of p1 whose edge passes closest to x, p0 the foot of x on that
    edge, a = |p0 - p1| / |p2 - p1|, d(x, p) = (1 - a)(d_G(p1, p) + |p0 - p1|)
    + a (d_G(p2, p) + |p0 - p2|); |p0 - x| is not added.

    The field exists (is not NaN) where the nearest point p is within its `reach`: by default
    `domain_factor` x its support radius; a field meshed on a grid coarser than the points'
    supports (`for_grid`) also reaches GRID_REACH voxels along each point's normal, so that a
    crossing cell has its 8 corners.

    References
    ----------
    J. Klein, G. Zachmann, "Point Cloud Surfaces using Geometric Proximity Graphs",
    Computers & Graphics 28(6), 2004.
    """

    def __init__(self, cloud: PointCloud, *, graph, lists: Neighbourhoods, h: np.ndarray, list_radius: np.ndarray,
                 masses: np.ndarray, params, tree: cKDTree | None = None, domain: float = 1.0,
                 stats: dict | None = None):
        self.cloud = cloud
        self.points = cloud.points
        self.point_normals = cloud.normals
        self.params = params
        self.graph_kind, self.k = params.graph, params.graph_k
        self.kernel, self.distance = params.kernel, params.distance
        self.bandwidth_mode = "auto" if params.auto_bandwidth else "fixed"
        self.graph = graph
        self.lists = lists
        self.h = h
        self.support = SUPPORT[self.kernel]
        #: Every point within list_radius[i] (graph distance) of point i is in its list.
        self.list_radius = list_radius
        self.masses = masses
        self.tree = tree if tree is not None else cKDTree(self.points)
        self.domain_factor = float(domain)
        #: (N,) The field exists where the nearest point p_i is within reach[i], or within
        #: grid_floor of it and reach[i] of its normal line (`for_grid`).
        self.reach = self.h * self.support * self.domain_factor
        self.grid_floor = 0.0
        #: Added to the rim's end (`rim`) x |direction|_1: half a voxel on a grid (`for_grid`).
        #: A cell with one NaN corner is skipped, so the mesh ends in the last cell whose
        #: corners all lie within the end: its width along the direction d is voxel x |d|_1
        #: (1 along an axis, sqrt 3 along a diagonal), and half of it puts the mesh's edge at the
        #: rim's end on average.
        self.rim_pad = 0.0
        self.stats = dict(stats or {})
        lo, hi = self.points.min(axis=0), self.points.max(axis=0)
        pad = float(lists.h.max()) * self.domain_factor
        self.bounds = AABB(lo - pad, hi + pad)
        self._kind = KERNEL_CODES[self.kernel]

    # -------------------------------------------------------------- evaluation
    def evaluate(self, points, *, sort: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
        """MLS value (N,) (NaN outside the domain; f < 0 inside) and fitted unit normal n(x) (N, 3).

        `sort`: evaluate the queries in grid-cell order (same results, fewer cache misses);
        None decides from their number and order (SORT_MIN_QUERIES, COHERENT_RUNS)."""
        x = as_points(points)
        if x.shape[0] == 0:
            return np.empty(0), np.empty((0, 3))
        if sort is True or (sort is None and x.shape[0] >= SORT_MIN_QUERIES):
            # Many queries in no particular order (metrics, projections, a user's samples):
            # each fit reads the lists of its nearest samples, and in random order those reads
            # miss the cache (0.77 M queries/s against 1.45 M/s in spatial order). Unless the
            # queries already come in runs within one grid cell, they are evaluated sorted by
            # cell and the results put back (1M random queries: 1.24 M/s; `bench_mls.py`).
            cid = self._grid.cell_ids(x)
            if sort or np.count_nonzero(cid[1:] == cid[:-1]) < COHERENT_RUNS * (cid.size - 1):
                # Any order of ties will do: every query is evaluated on its own.
                order = np.argsort(cid)
                fo, no = self._evaluate(np.take(x, order, axis=0))
                f, nrm = np.empty_like(fo), np.empty_like(no)
                f[order], nrm[order] = fo, no
                return f, nrm
        return self._evaluate(x)

    def _evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Bounded search: beyond the largest support there is no surface, and an unbounded
        # nearest-neighbour query far from the data (e.g. the centre of a sphere) is the
        # KD-tree's worst case.
        nn = self._grid.nearest(x, self._reach)
        f = np.full(x.shape[0], np.nan)
        nrm = np.full((x.shape[0], 3), np.nan)
        near = nn < self.points.shape[0]
        if not near.all():
            if not near.any():
                return f, nrm
            fi, ni = np.empty(int(near.sum())), np.empty((int(near.sum()), 3))
            xn, nnn = x[near], nn[near]
            self._eval(xn, nnn, fi, ni)
            self._two_sheets(xn, nnn, fi, ni)
            f[near], nrm[near] = fi, ni
            return f, nrm
        self._eval(x, nn, f, nrm)
        self._two_sheets(x, nn, f, nrm)
        return f, nrm

    @cached_property
    def _grid(self) -> "PointGrid":
        return PointGrid(self.points, tree=self.tree)

    @cached_property
    def _reach(self) -> float:
        return max(float(self.reach.max()), self.grid_floor) * (1 + 1e-9)

    def for_grid(self, voxel: float) -> "MLSField":
        """This field, existing up to GRID_REACH x `voxel` off each point along its normal: a
        view sharing every array, for meshing on a grid of cell side `voxel`.

        The field is NaN past a support radius of the nearest point, and the automatic
        bandwidth gives a dense region a small support (a fixed count of neighbours). On a
        grid whose cells are larger than that (the resolution cap on a dense scan: a LiDAR
        tile at 512 cells has cells of 5 spacings), the corners of the cells that cross the
        surface lay farther than a support from their nearest point, and the surface got holes
        exactly where the data was densest (a 200k-point LiDAR tile at resolution 230: recall
        0.38, against 0.97 at 1024). A crossing cell's corner is within a cell diagonal of the
        surface, and on a densely sampled surface within about that of a point (GRID_REACH).
        The extra reach holds only where the query's offset from the nearest point's normal
        line is within that point's own reach: off the sheet, not past its rim (an open
        2 x 2 square meshed at 32 cells: area 4.48 with that test, 4.66 without; at 64 cells
        and at its automatic resolution 4.75 and 4.65 either way, the open-rim flare of
        issue 11 §3). Where the supports are larger than the floor (every sample cloud at its
        automatic resolution) nothing changes.
        """
        import copy

        view = copy.copy(self)
        for name in ("_reach", "_kernel_args"):
            view.__dict__.pop(name, None)
        view.grid_floor = GRID_REACH * float(voxel)
        view.rim_pad = 0.5 * float(voxel)
        return view

    @cached_property
    def rim(self) -> tuple[np.ndarray, np.ndarray]:
        """The open boundary: (direction (N, 3), offset (N,)). The field is NaN where the
        nearest point p lies on a rim and the query is farther than offset[p] (+ `rim_pad`)
        past it along direction[p], the outward tangent; offset is inf off the rim.

        Without it the surface went on up to a support radius past the data at a scan's hole
        rims and a sheet's edge (an open 2 x 2 square at 64 cells: area 4.75, issue 11 §3).
        A rim point (`rim_directions`): its nearest RIM_NEIGHBOURS within RIM_SUPPORTS x its
        support leave an angular gap wider than RIM_GAP on its tangent plane; the offset is
        RIM_OFFSET x the median nearest-neighbour distance around it (about half the sample
        spacing sqrt(area / points) of a random sampling, one step of a scan's)."""
        (direction, tau) = self._rims_and_sheets[0]
        return direction, RIM_OFFSET * tau

    @cached_property
    def _rims_and_sheets(self):
        """`rim_directions`, `other_sheet`'s lists, `face_support` and each point's face-plane
        offset (`_own_face_bound`) from one KD-tree query (the rims' nearest RIM_NEIGHBOURS hold
        the SHEET_NEIGHBOURS nearest: a second query of 17 neighbours took 3.3 s at 1M points)."""
        pts = self.points
        n = pts.shape[0]
        k = int(min(SHEET_NEIGHBOURS, n - 1, RIM_NEIGHBOURS))
        nrm = np.ascontiguousarray(self.point_normals, dtype=np.float64)
        support = _supported(self.graph.indptr.astype(np.int64), self.graph.indices.astype(np.int64), nrm,
                             SHARP_SUPPORT_COS)
        parts = []
        plane_off = np.zeros(n)

        def sheets(s0, idx):
            own = np.arange(s0, s0 + idx.shape[0], dtype=np.int64)
            cols = np.ascontiguousarray(idx[:, :k + 1])
            # Every point off by SHEET_COS goes in the lists here, those not on a face go below;
            # a nearest point whose normal lies within acos(SHARP_SUPPORT_COS) of the point's own
            # puts it on a face too (`face_support`; oriented, unlike the graph test's lines: the
            # far side of a thin wall is not the same face).
            counts = np.zeros(own.size, dtype=np.int64)
            agree = np.zeros(own.size)
            _other_sheet(own, cols, pts, nrm, SHEET_COS, counts, np.empty(0, dtype=np.int64), SHARP_SUPPORT_COS,
                         agree, plane_off[s0:s0 + own.size])
            np.maximum(support[s0:s0 + own.size], agree, out=support[s0:s0 + own.size])
            offs = np.zeros(own.size + 1, dtype=np.int64)
            np.cumsum(counts, out=offs[1:])
            out = np.empty(int(offs[-1]), dtype=np.int64)
            if out.size:
                _other_sheet(own, cols, pts, nrm, SHEET_COS, offs[:-1].copy(), out, SHARP_SUPPORT_COS, agree,
                             plane_off[s0:s0 + own.size])
            parts.append((s0, offs, out))

        rims = rim_directions(pts, nrm, RIM_SUPPORTS * self.h * self.support, tree=self.tree,
                              on_block=sheets if k >= 1 else None)
        indptr = np.zeros(n + 1, dtype=np.int64)
        for s0, offs, out in parts:
            indptr[s0 + 1:s0 + offs.size] = indptr[s0] + offs[1:]
        indices = np.concatenate([out for _, _, out in parts]) if parts else np.empty(0, dtype=np.int64)
        keep = support[indices] > 0.0
        kept = np.zeros(indices.size + 1, dtype=np.int64)
        np.cumsum(keep, out=kept[1:])
        return rims, (kept[indptr], indices[keep]), support, plane_off

    @cached_property
    def face_support(self) -> np.ndarray:
        """(N,) 1.0 where a graph neighbour's normal, or one of its SHEET_NEIGHBOURS nearest
        points', agrees with the point's (SHARP_SUPPORT_COS): only such points make up the
        second face of `_mls_eval`'s sharp value and the other sheet of `_two_sheets`."""
        return self._rims_and_sheets[2]

    @cached_property
    def other_sheet(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR (indptr (N + 1,), indices) of each point's nearest points on another sheet
        (SHEET_COS, SHEET_NEIGHBOURS; see there): most points have none."""
        return self._rims_and_sheets[1]

    def _two_sheets(self, x, nn, f, nrm):
        """Where the nearest sample's neighbours hold another sheet, the value of that sheet's
        fit where it is the larger (diverging sheets) or the smaller (converging), for its
        SHEET_CANDIDATES nearest points; then at a crease the nearest sample's own face plane as
        a bound (OWN_FACE_LINE_COS): SHEET_COS."""
        optr, oidx = self.other_sheet
        if oidx.size == 0:
            return
        cand = np.empty((x.shape[0], SHEET_CANDIDATES), dtype=np.int64)
        _other_candidates(x, nn, f, self.points, self.point_normals, optr, oidx, SHEET_SIDE, cand)
        for col in range(SHEET_CANDIDATES):
            sel = np.flatnonzero(cand[:, col] != -1)
            if sel.size == 0:
                continue
            c = cand[sel, col]
            convex = c >= 0
            j = np.where(convex, c, -2 - c)
            f2, n2 = np.empty(sel.size), np.empty((sel.size, 3))
            self._eval(np.ascontiguousarray(x[sel]), j, f2, n2)
            f1 = f[sel]
            with np.errstate(invalid="ignore"):
                take = np.where(convex, f2 > f1, f2 < f1)
            sel = sel[take]
            f[sel] = f2[take]
            nrm[sel] = n2[take]
        _own_face_bound(x, nn, f, nrm, self.points, self.point_normals, self.face_support,
                        self._rims_and_sheets[3], optr, oidx, SHEET_SIDE, OWN_FACE_LINE_COS)

    @cached_property
    def _kernel_args(self):
        L = self.lists
        return (self.points, self.point_normals, self.masses, self.h, self.graph.indptr.astype(np.int64),
                self.graph.indices.astype(np.int64), L.indptr, L.indices, L.dist, self._kind,
                np.ascontiguousarray(self.reach, dtype=np.float64), float(self.grid_floor), self.rim[0],
                self.rim[1], float(self.rim_pad), self.distance == "geodesic", self.face_support)

    def _eval(self, x, nn, f, nrm):
        _mls_eval(x, nn.astype(np.int64), *self._kernel_args, f, nrm)

    def _value(self, p):
        return self.evaluate(p)[0]

    def _gradient(self, p):
        # grad f = n(x) + (d n / dx)^T (x - a) - (d a / dx)^T n: on the surface (x - a ~ n f = 0)
        # and with a slowly varying a, the fitted normal is the gradient to first order. It costs
        # one evaluation instead of six; `central_gradient(field, p)` gives the finite-difference one.
        return self.evaluate(p)[1]

    def normal(self, points) -> np.ndarray:
        """Fitted normal n(x) of the local plane (NaN outside the domain): the MLS surface normal."""
        return self.evaluate(points)[1]

    @property
    def ray_step(self) -> float:
        return 0.5 * float(np.median(self.h)) * self.support

    @cached_property
    def band(self) -> Band:
        """Where the surface can be: within the largest support radius of a point."""
        return Band(self.points, float((self.h * self.support).max()) * self.domain_factor)

    def narrow_band(self, resolution: int, *, voxel: float | None = None, support_median: float | None = None,
                    gap_median: float | None = None, cap: float | None = None) -> Band:
        """The band to mesh at `resolution` cells along the points' longest side: grid nodes
        within a radius of a point are evaluated.

        The zero set lies within the noise and the fit's smoothing offset of the points, far
        inside the kernel support; a cell crossing it needs its 8 corners evaluated. So the
        radius of point i is max(2 sqrt(3) voxels, 0.4 x the median support, GAP_FACTOR x g_i
        + sqrt(3) voxels), capped by the domain (the largest support): a third to a half of the
        nodes of the whole domain, for the same mesh. g_i is point i's distance to its 6th
        nearest point, at most GAP_CAP x the larger of the cloud's median and the local one (the
        neighbours' median over sqrt 2, see below): the surface in a gap between samples lies
        up to about that far from every one of them, and the corners of its cell a cell
        diagonal farther; without the term the sample clouds' meshes had holes (the counts are
        in benchmarks/README.md, "The narrow band's gap term"). The cap keeps a range scan's
        occlusion holes open (`tests/test_accuracy.py`).

        A field that is a piece of a larger cloud (a tile, `reconstruction.tiles`) passes the
        whole cloud's figures, so that every tile draws the same band: `voxel` (the grid's cell
        side; default the points' longest side over `resolution`), `support_median` (the median
        support radius), `gap_median` (the median 6th-neighbour distance) and `cap`.
        """
        pts = self.points
        if voxel is None:
            extent = float((pts.max(axis=0) - pts.min(axis=0)).max())
            voxel = extent / resolution
        support = self.h * self.support
        cap = float(support.max()) * self.domain_factor if cap is None else cap
        base = max(2.0 * np.sqrt(3.0) * voxel,
                   0.4 * (float(np.median(support)) if support_median is None else support_median))
        k = min(GAP_NEIGHBOUR, pts.shape[0] - 1)
        d, nbr = own_knn(self.tree, pts, k + 1)
        d6 = d[:, k]
        med6 = float(np.median(d6)) if gap_median is None else gap_median
        if self.params.local_gap_cap:
            # The cap follows the local spacing (a sampling 10x sparser at one end of a cloud has
            # 3x the gaps there; the global median capped them and left the ellipsoid's sparse tip
            # with 6 boundary edges): the median of the neighbours' own d6, over sqrt(2). At a
            # hole's rim every neighbourhood is one-sided, which inflates that median by about
            # sqrt(2) (half a disk holds the 6 nearest): so a rim keeps the global cap (the
            # range scan's occlusion holes stay open), a sparse region gets its own.
            local = np.median(d6[nbr[:, 1:]], axis=1) / np.sqrt(2.0)
            gap = np.minimum(d6, GAP_CAP * np.maximum(med6, local))
        else:
            gap = np.minimum(d6, GAP_CAP * med6)
        radius = np.minimum(cap, np.maximum(base, GAP_FACTOR * gap + np.sqrt(3.0) * voxel))
        return Band(pts, radius)

    # -------------------------------------------------------------- rays
    @cached_property
    def occupancy(self) -> Occupancy:
        """Cells of half the median support within a support radius of a point: the ray
        marcher evaluates the MLS only there (`fields.base.generic_intersect`)."""
        return Occupancy.around(self.points, reach=float((self.h * self.support).max()) * self.domain_factor,
                                cell=0.5 * float(np.median(self.h)) * self.support, bounds=self.bounds)
