"""Tests of reconstruction._validate's shared argument checks (the ones the public functions build on)."""
import numpy as np
import pytest

from reconstruction._validate import MeshArrays, as_mesh, integer


@pytest.mark.parametrize("x", [0, 7, -3, np.int64(5), np.int32(-2), np.uint8(200)])
def test_integer_accepts_python_and_numpy_integers_as_int(x):
    v = integer(x, name="n")
    assert v == int(x) and type(v) is int


@pytest.mark.parametrize("x, got", [(3.0, "float"), (2.5, "float"), (True, "bool"), (np.bool_(True), "bool"),
                                    ("3", "str"), (None, "NoneType"), (np.float64(4.0), "float64")])
def test_integer_rejects_everything_else_by_type(x, got):
    with pytest.raises(TypeError, match=f"^width must be an integer, got {got}$"):
        integer(x, name="width")


def test_integer_bounds_are_inclusive_and_named():
    assert integer(2, name="r", minimum=2, maximum=2) == 2
    with pytest.raises(ValueError, match=r"^resolution must be >= 2, got 1$"):
        integer(1, name="resolution", minimum=2)
    with pytest.raises(ValueError, match=r"^k must be <= 10, got 11$"):
        integer(11, name="k", maximum=10)
    with pytest.raises(ValueError, match=r"^n must be >= 0, got -4$"):
        integer(np.int64(-4), name="n", minimum=0)  # the value, not numpy's repr
    assert integer(-10**30, name="any") == -10**30  # no bound: any integer


def test_as_mesh_returns_contiguous_float64_and_int64_arrays():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    f = np.array([[0, 1, 2]], dtype=np.int32)
    m = as_mesh(MeshArrays(v, f))
    assert isinstance(m, MeshArrays)
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    assert m.vertices.flags.c_contiguous and m.faces.flags.c_contiguous
    assert np.array_equal(m.vertices, v) and np.array_equal(m.faces, f)


@pytest.mark.parametrize("faces, match", [
    (np.zeros((0, 3), dtype=np.int64), "m must be a mesh with at least one face, got an empty mesh"),
    (np.array([[0, 1]]), r"m.faces must be an \(F, 3\) integer array, got shape \(1, 2\)"),
    (np.array([[0.0, 1.0, 2.0]]), r"m.faces must be an \(F, 3\) integer array, got shape \(1, 3\) dtype float64"),
    (np.array([[0, 1, 3]]), r"m.faces must index 3 vertices, got indices in \[0, 3\]"),
    (np.array([[-1, 1, 2]]), r"m.faces must index 3 vertices, got indices in \[-1, 2\]"),
])
def test_as_mesh_errors_name_the_argument(faces, match):
    v = np.eye(3)
    with pytest.raises(ValueError, match=match):
        as_mesh(MeshArrays(v, faces), name="m")
    with pytest.raises(ValueError, match=r"m.vertices must have shape \(N, 3\)"):
        as_mesh(MeshArrays(np.zeros((3, 2)), faces), name="m")
