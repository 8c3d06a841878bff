"""A stand-in for the reconstruction library: jobs that take a chosen time (the life-cycle tests, bench --fake).

`install(monkeypatch)` replaces the functions of `service.library`; worker processes see
the replacement only with the "fork" start method.
"""
from __future__ import annotations

import io
import time
from types import SimpleNamespace

import numpy as np
import trimesh

from reconstruction.cloud import PointCloud
from reconstruction.errors import CloudFormatError

DELAY_S = {"value": 0.0}
STAGES = ("preprocess", "graph", "normals", "neighbourhoods", "polygonize", "postprocess")


def read_cloud(path, *, format=None, max_points=None):
    data = open(path, "rb").read() if not isinstance(path, bytes) else path
    if format is None:
        format = "ply" if data.startswith(b"ply") else "xyz"
    if format == "xyz":
        rows = []
        for i, line in enumerate(data.decode("ascii", "replace").splitlines(), 1):
            parts = line.split()
            if not parts:
                continue
            try:
                rows.append([float(x) for x in parts[:3]])
            except ValueError:
                raise CloudFormatError(f"xyz line {i}: expected 3 numbers, got {line[:40]!r}") from None
            if len(parts) < 3:
                raise CloudFormatError(f"xyz line {i}: expected 3 numbers, got {len(parts)}")
        return PointCloud(np.array(rows, dtype=float).reshape(-1, 3), meta={"format": "xyz"})
    if not data.startswith(b"ply"):
        raise CloudFormatError("PLY header line 1: expected 'ply'")
    head, _, body = data.partition(b"end_header\n")
    n = int([ln for ln in head.split(b"\n") if ln.startswith(b"element vertex")][0].split()[-1])
    if b"binary_little_endian" in head:
        ncol = head.count(b"property")
        pts = np.frombuffer(body, dtype="<f4").reshape(n, ncol)[:, :3]
    else:
        pts = np.loadtxt(io.BytesIO(body)).reshape(n, -1)[:, :3]
    return PointCloud(pts.astype(float), meta={"format": "ply"})


def reconstruct(cloud, *, progress=None, **params):
    for s in STAGES:
        if progress:
            progress(s, 0.0)
        time.sleep(DELAY_S["value"] / len(STAGES))
        if progress:
            progress(s, 1.0)
    lo, hi = cloud.points.min(0), cloud.points.max(0)
    m = trimesh.creation.icosphere(subdivisions=2)
    m.apply_scale(0.5 * (hi - lo))
    m.apply_translation(0.5 * (lo + hi))
    return SimpleNamespace(mesh=m, stats={"fake": True}, timings={s: 0.001 for s in STAGES}, field=None)


def mesh_bytes(mesh, fmt, *, name=None):
    out = mesh.export(file_type=fmt)
    return out.encode() if isinstance(out, str) else out


def build_field(cloud, **params):
    from reconstruction.fields.quadrics import sphere

    lo, hi = cloud.points.min(0), cloud.points.max(0)
    return sphere(float(0.5 * (hi - lo).max()), center=0.5 * (lo + hi))


def render(surface, bounds, *, width, height, azimuth, elevation, distance, fov, mode, fmt):
    from PIL import Image

    if fmt == "npy":
        buf = io.BytesIO()
        np.save(buf, np.full((height, width), np.inf, np.float32))
        return buf.getvalue()
    buf = io.BytesIO()
    Image.fromarray(np.full((height, width), 128, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def install(monkeypatch):
    import service.library as lib

    for name in ("read_cloud", "reconstruct", "mesh_bytes", "build_field", "render"):
        monkeypatch.setattr(lib, name, globals()[name])
    monkeypatch.setattr(lib, "cloud_formats", lambda: ("ply", "xyz"))
    monkeypatch.setattr(lib, "stages", lambda: STAGES)
