"""Small numba building blocks shared by the kernels: 3x3 symmetric eigen-solvers and a binary heap.

Every per-point fit in the library (PCA normals, the outlier filter's plane test, the noise
estimate, the MLS query) solves a 3x3 symmetric eigenproblem inside a numba kernel, where
numpy's `eigh` cannot be called per point at speed; the bounded Dijkstra needs a heap on
preallocated arrays, which `heapq` (Python objects) cannot be in nopython mode. Written by
hand for that reason, once, here.

Two eigen-solvers, on purpose: `eig3` returns all three pairs (PCA needs the spread of the
other two eigenvalues), `smallest_eigvec` only the normal of the MLS plane, with the vector
taken as the longest cross product of two rows of (A - lambda I), which is what the query
kernel needs at a third of the cost. They agree to rounding on well-conditioned matrices;
replacing one by the other changes the meshes in the last bits, so each keeps its callers.
"""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["eig3", "eig3_many", "smallest_eigvec", "heap_push", "heap_pop"]


@nb.njit(cache=True, nogil=True, inline="always")
def eig3(a00, a01, a02, a11, a12, a22):
    """Ascending eigenvalues of a symmetric 3x3 matrix and the unit eigenvector of the smallest.

    Eigenvalues by the trigonometric solution of the characteristic cubic
    (after scaling by the largest entry), the eigenvector as the longest cross
    product of two rows of A - lambda_0 I; when lambda_0 is a double
    eigenvalue (A - lambda_0 I has rank 1) any unit vector orthogonal to its
    non-zero row, and (0, 0, 1) for a multiple of the identity.
    """
    scale = max(abs(a00), abs(a01), abs(a02), abs(a11), abs(a12), abs(a22))
    if scale == 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    a00 /= scale
    a01 /= scale
    a02 /= scale
    a11 /= scale
    a12 /= scale
    a22 /= scale
    q = (a00 + a11 + a22) / 3.0
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    if p2 <= 1e-30:
        return q * scale, q * scale, q * scale, 0.0, 0.0, 1.0
    p = np.sqrt(p2)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * p2 * p)
    r = min(1.0, max(-1.0, r))
    phi = np.arccos(r) / 3.0
    l2 = q + 2.0 * p * np.cos(phi)
    l0 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l1 = 3.0 * q - l0 - l2
    m00 = a00 - l0
    m11 = a11 - l0
    m22 = a22 - l0
    # rows of M = A - l0 I: (m00, a01, a02), (a01, m11, a12), (a02, a12, m22)
    c0x = a01 * a12 - a02 * m11
    c0y = a02 * a01 - m00 * a12
    c0z = m00 * m11 - a01 * a01
    c1x = a01 * m22 - a02 * a12
    c1y = a02 * a02 - m00 * m22
    c1z = m00 * a12 - a01 * a02
    c2x = m11 * m22 - a12 * a12
    c2y = a12 * a02 - a01 * m22
    c2z = a01 * a12 - m11 * a02
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    best = max(n0, n1, n2)
    rows_sq = max(m00 * m00 + a01 * a01 + a02 * a02, a01 * a01 + m11 * m11 + a12 * a12,
                  a02 * a02 + a12 * a12 + m22 * m22)
    if best > 1e-20 * rows_sq * rows_sq and best > 0.0:
        if n0 == best:
            x, y, z = c0x, c0y, c0z
        elif n1 == best:
            x, y, z = c1x, c1y, c1z
        else:
            x, y, z = c2x, c2y, c2z
        inv = 1.0 / np.sqrt(best)
        return l0 * scale, l1 * scale, l2 * scale, x * inv, y * inv, z * inv
    # double smallest eigenvalue: any vector orthogonal to the largest row of M
    r0 = m00 * m00 + a01 * a01 + a02 * a02
    r1 = a01 * a01 + m11 * m11 + a12 * a12
    r2 = a02 * a02 + a12 * a12 + m22 * m22
    if r0 >= r1 and r0 >= r2:
        ux, uy, uz = m00, a01, a02
    elif r1 >= r2:
        ux, uy, uz = a01, m11, a12
    else:
        ux, uy, uz = a02, a12, m22
    if abs(ux) <= abs(uy) and abs(ux) <= abs(uz):
        x, y, z = 0.0, -uz, uy
    elif abs(uy) <= abs(uz):
        x, y, z = uz, 0.0, -ux
    else:
        x, y, z = -uy, ux, 0.0
    inv = 1.0 / np.sqrt(x * x + y * y + z * z)
    return l0 * scale, l1 * scale, l2 * scale, x * inv, y * inv, z * inv


@nb.njit(cache=True, nogil=True, parallel=True)
def eig3_many(cov):
    n = cov.shape[0]
    vals = np.empty((n, 3))
    vecs = np.empty((n, 3))
    for i in nb.prange(n):
        c = cov[i]
        l0, l1, l2, x, y, z = eig3(c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2])
        vals[i, 0] = l0
        vals[i, 1] = l1
        vals[i, 2] = l2
        vecs[i, 0] = x
        vecs[i, 1] = y
        vecs[i, 2] = z
    return vals, vecs


@nb.njit(cache=True, nogil=True, inline="always")
def smallest_eigvec(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix.

    Eigenvalues in closed form (trigonometric solution of the characteristic cubic),
    the vector as the longest cross product of two rows of (A - lambda I).
    """
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    if p2 <= 1e-300:
        return 0.0, 0.0, 1.0
    p = np.sqrt(p2 / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * p * p * p)
    if r <= -1.0:
        phi = np.pi / 3.0
    elif r >= 1.0:
        phi = 0.0
    else:
        phi = np.arccos(r) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2:
        s = np.sqrt(n0)
        return c0x / s, c0y / s, c0z / s
    if n1 >= n2:
        s = np.sqrt(n1)
        return c1x / s, c1y / s, c1z / s
    s = np.sqrt(n2)
    if s == 0.0:
        return 0.0, 0.0, 1.0
    return c2x / s, c2y / s, c2z / s


@nb.njit(cache=True, nogil=True)
def heap_push(hd, hv, size, d, v):
    """Push (d, v) on the binary min-heap (hd, hv)[:size]; return the new size.

    The sift moves a hole up and writes (d, v) once, instead of swapping pairs: the same
    comparisons and the same final order as the swapping form, with half the stores
    (bounded Dijkstra: 8-10 % of its time)."""
    i = size
    while i > 0:
        p = (i - 1) >> 1
        if hd[p] <= d:
            break
        hd[i] = hd[p]
        hv[i] = hv[p]
        i = p
    hd[i] = d
    hv[i] = v
    return size + 1


@nb.njit(cache=True, nogil=True)
def heap_pop(hd, hv, size):
    """Pop the smallest (d, v) of the heap (hd, hv)[:size]: return d, v and the new size.
    The last entry sifts down as a hole (see `heap_push`)."""
    d, v = hd[0], hv[0]
    size -= 1
    x, xv = hd[size], hv[size]
    i = 0
    while True:
        l = 2 * i + 1
        if l >= size:
            break
        r = l + 1
        c = r if (r < size and hd[r] < hd[l]) else l
        if x <= hd[c]:
            break
        hd[i] = hd[c]
        hv[i] = hv[c]
        i = c
    hd[i] = x
    hv[i] = xv
    return d, v, size
