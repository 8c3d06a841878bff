"""Tiny clouds for the service tests, written by hand (independent of reconstruction.io's writers)."""
from __future__ import annotations

import numpy as np


def sphere_cloud(n: int = 2000, *, radius: float = 1.0, center=(0.0, 0.0, 0.0), rng=0):
    """Points evenly spread on a sphere (Fibonacci lattice, jittered by `rng`) and their outward normals."""
    rng = np.random.default_rng(rng)
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i + rng.uniform(0, 1e-3, n)
    nrm = np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
    return np.asarray(center) + radius * nrm, nrm


def ply_ascii(points, normals=None) -> bytes:
    """An ASCII PLY with x y z (and nx ny nz) per vertex."""
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    head = ["ply", "format ascii 1.0", f"element vertex {len(points)}"]
    head += [f"property float {p}" for p in props] + ["end_header"]
    data = points if normals is None else np.hstack([points, normals])
    body = "\n".join(" ".join(f"{v:.7g}" for v in row) for row in data)
    return ("\n".join(head) + "\n" + body + "\n").encode()


def ply_binary(points, normals=None) -> bytes:
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    head += [f"property float {p}" for p in props] + ["end_header"]
    data = points if normals is None else np.hstack([points, normals])
    return ("\n".join(head) + "\n").encode() + np.ascontiguousarray(data, dtype="<f4").tobytes()


def xyz_text(points) -> bytes:
    return ("\n".join(" ".join(f"{v:.7g}" for v in row) for row in points) + "\n").encode()
