"""`knn.PointTree`: a surface build's own-point kNN queries answered from one table."""
import pickle

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reconstruction import knn
from reconstruction.knn import PointTree, forget_own_knn, own_knn
from reconstruction.mls import GAP_NEIGHBOUR
from reconstruction.pipeline import reconstruct
from reconstruction.cloud import PointCloud


@pytest.fixture(scope="module")
def points():
    return np.random.default_rng(3).normal(size=(3000, 3))


@pytest.mark.parametrize("rows", [None, "array", "slice"])
@pytest.mark.parametrize("k", [2, 7, 33, 41])
def test_the_table_answers_as_a_fresh_query(points, k, rows):
    tree = PointTree(points, prefetch=41)
    tree.own_knn(41)  # the table, at its full k
    sel = {None: None, "array": np.array([5, 0, 2999, 17, 17]), "slice": slice(3, None, 7)}[rows]
    d, i = tree.own_knn(k, sel)
    q = points if sel is None else points[sel]
    d0, i0 = cKDTree(points).query(q, k=k)
    np.testing.assert_array_equal(d, d0)  # the same distances to the last bit
    np.testing.assert_array_equal(i, i0)
    assert i.dtype == np.int64 and d.flags.c_contiguous and i.flags.c_contiguous


def test_answers_are_fresh_arrays_and_the_table_is_computed_once(points, monkeypatch):
    built = []
    real = knn._leaf_order_query
    monkeypatch.setattr(knn, "_leaf_order_query", lambda tree, k: built.append(k) or real(tree, k))
    tree = PointTree(points, prefetch=20)
    d, i = tree.own_knn(5)
    d[:] = -1.0
    i[:] = -1
    d2, i2 = tree.own_knn(12)
    assert built == [20]  # the first request computed the prefetch's k, the second sliced it
    assert (d2[:, :5] >= 0).all() and (i2[:, :5] >= 0).all()
    tree.own_knn(30)  # past the table: computed again, larger
    assert built == [20, 30]


def test_a_sample_query_before_any_table_computes_none(points, monkeypatch):
    built = []
    monkeypatch.setattr(knn, "_leaf_order_query", lambda tree, k: built.append(k))
    tree = PointTree(points, prefetch=41)
    d, i = tree.own_knn(3, slice(None, None, 10))
    assert built == [] and d.shape == (300, 3)
    np.testing.assert_array_equal(i, cKDTree(points).query(points[::10], k=3)[1])


def test_forget_keeps_the_first_columns_and_stops_the_prefetch(points):
    tree = PointTree(points, prefetch=41)
    tree.own_knn(41)
    forget_own_knn(tree, keep=7)
    assert tree._own[0].shape == (3000, 7) and tree.prefetch == 0
    d, i = tree.own_knn(9)  # past the kept columns: exactly the k asked
    assert tree._own[0].shape == (3000, 9)
    np.testing.assert_array_equal(i, cKDTree(points).query(points, k=9)[1])
    forget_own_knn(tree)
    assert tree._own is None
    forget_own_knn(cKDTree(points))  # a plain tree: nothing to drop, no error


def test_other_trees_and_other_arrays_get_a_plain_query(points):
    plain = cKDTree(points)
    d, i = own_knn(plain, points, 4, np.array([1, 2]))
    assert d.shape == (2, 4)
    tree = PointTree(points, prefetch=41)
    copy = points.copy()  # not the tree's own array: never the table
    d, i = own_knn(tree, copy, 4)
    assert tree._own is None
    np.testing.assert_array_equal(i, plain.query(points, k=4)[1])


def test_a_pickled_tree_still_answers(points):
    tree = PointTree(points, prefetch=41)
    tree.own_knn(41)
    back = pickle.loads(pickle.dumps(tree))
    d, i = back.own_knn(6)
    np.testing.assert_array_equal(i, cKDTree(points).query(points, k=6)[1])


def test_a_reconstruction_computes_one_table_and_leaves_only_the_gap_columns(monkeypatch):
    built = []
    real = knn._leaf_order_query
    monkeypatch.setattr(knn, "_leaf_order_query", lambda tree, k: built.append(k) or real(tree, k))
    p = np.random.default_rng(2).normal(size=(6000, 3))
    cloud = PointCloud(p / np.linalg.norm(p, axis=1, keepdims=True))
    rec = reconstruct(cloud, resolution=64)
    assert built == [knn.OWN_KNN_PREFETCH]  # every own-point query of the build: one table
    tree = rec.field.tree
    assert isinstance(tree, PointTree)
    assert tree._own[0].shape[1] == GAP_NEIGHBOUR + 1  # the rest dropped before the meshing
