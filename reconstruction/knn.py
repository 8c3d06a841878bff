"""One KD-tree per point set that answers "the k nearest of its own points" once.

A surface build asks the tree of its points for their own k nearest neighbours 12-20
times, each with its own k: the k-SIG graph (5), the noise estimate (2, then 33 for the
sheet planes), the curvature fits (41), the rims (2, 33), the field's spacing and gap cap
(2, 7), the automatic resolution and the slope test (2). Measured on a 30k-point scan
(warm, `benchmarks/bench_knn.py`): 0.46 s of KD queries in a 1.51 s build (0.13 s with the
table), 1.9 s of 13.6 s on a 200k-point torus (0.56 s). `PointTree`
computes the table once, at the largest k the build needs (`prefetch`), and every later
request is a slice of it: the k nearest of a point, sorted by distance, are the first k of
its K nearest, the same distances to the last bit (the same kd-tree code computes them).
Only the order of exactly tied neighbours could differ from a fresh query's.

scipy's cKDTree has no such cache and no k-nearest-of-itself query, hence this subclass;
it stays a cKDTree for every other use (ball queries, queries of other points, pickling:
a tree rebuilt from a pickle has no table and computes it again when asked).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["PointTree", "own_knn", "is_own", "forget_own_knn", "OWN_KNN_PREFETCH"]

#: The largest k a default surface build asks for (`bandwidth.QUADRIC_NEIGHBOURS` + 1): the
#: table is computed at this k on the first request, whatever k that request wants.
OWN_KNN_PREFETCH = 41


class PointTree(cKDTree):
    """A cKDTree with a memo of its points' own k nearest neighbours (`own_knn`).

    Parameters
    ----------
    data : (N, 3) array
        The points (kept by reference when they are C-contiguous float64, as in cKDTree).
    prefetch : int, default 0
        The table's k when the first full request asks for fewer.
    """

    def __init__(self, data, prefetch: int = 0, **kwargs):
        super().__init__(data, **kwargs)
        self.prefetch = int(prefetch)
        self._own = None

    def own_knn(self, k: int, rows=None):
        """(M, k) distances and (M, k) int64 indices of the k nearest points (self
        included, first unless a copy of it ties) of rows (all points if None; an index
        array or a slice). Fresh arrays: the caller may write into them."""
        k = int(k)
        table = getattr(self, "_own", None)
        if table is None or table[0].shape[1] < k:
            if rows is not None or k > self.n:
                # A sample's query does not pay for a table nobody may ask for again; a k
                # past the point count keeps cKDTree's padding (inf, n).
                return _plain_query(self, self.data, k, rows)
            kk = min(max(k, getattr(self, "prefetch", 0)), self.n)
            table = _leaf_order_query(self, kk)
            self._own = table
        d, i = table
        sel = slice(None) if rows is None else rows
        return np.array(d[sel, :k], order="C"), np.array(i[sel, :k], dtype=np.int64, order="C")

    def forget_own_knn(self, keep: int = 0) -> None:
        """Drop the table (its memory: N x K x 12 bytes) but its first `keep` columns, and
        the prefetch: a later request past them queries (and keeps) only the k it asks for."""
        table = getattr(self, "_own", None)
        self.prefetch = 0
        if table is None or keep <= 0:
            self._own = None
        elif table[0].shape[1] > keep:
            self._own = (np.array(table[0][:, :keep], order="C"), np.array(table[1][:, :keep], order="C"))


def is_own(tree, points: np.ndarray) -> bool:
    """Whether `tree` is a `PointTree` built on this very array (its table answers for it)."""
    return isinstance(tree, PointTree) and points is tree.data


def own_knn(tree, points: np.ndarray, k: int, rows=None):
    """`tree.query(points[rows], k)` for the tree's own points, as 2-D arrays (int64 indices),
    from the `PointTree` table when `is_own(tree, points)`, else a plain query."""
    return tree.own_knn(k, rows) if is_own(tree, points) else _plain_query(tree, points, k, rows)


def _plain_query(tree, points: np.ndarray, k: int, rows):
    q = points if rows is None else points[rows]
    d, i = tree.query(q, k=k, workers=-1)
    return d.reshape(-1, k), i.reshape(-1, k).astype(np.int64, copy=False)


def forget_own_knn(tree, keep: int = 0) -> None:
    """`PointTree.forget_own_knn` (any other tree: nothing to drop)."""
    if isinstance(tree, PointTree):
        tree.forget_own_knn(keep)


def _leaf_order_query(tree: cKDTree, k: int):
    """Every point's k nearest, queried in the tree's leaf order (neighbours in space one
    after the other share the cache: about 4x faster than input order on a million
    random-order points), answered in point order."""
    leaf = np.asarray(tree.indices)
    d, i = tree.query(tree.data[leaf], k=k, workers=-1)
    d = d.reshape(-1, k)
    i = i.reshape(-1, k)
    out_d = np.empty_like(d)
    # Indices as int32 where they fit: the table is 12 bytes an entry, not 16 (answers are int64).
    out_i = np.empty(i.shape, dtype=np.int32 if tree.n < 2 ** 31 else np.int64)
    out_d[leaf] = d
    out_i[leaf] = i
    return out_d, out_i
