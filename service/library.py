"""The service's one door into the reconstruction library (imports are lazy: the server starts fast)."""
from __future__ import annotations

import importlib
import logging
from pathlib import Path

__all__ = ["read_cloud", "cloud_formats", "mesh_formats", "media_type", "mesh_bytes", "load_mesh",
           "reconstruct", "build_field", "render", "parameters", "cloud_bounds"]

MESH_FORMATS = ("ply", "obj", "stl", "off", "glb")
_FALLBACK_CLOUD_FORMATS = ("ply", "xyz")
_FALLBACK_MEDIA = {"ply": "application/x-ply", "obj": "model/obj", "stl": "model/stl", "off": "model/x-off",
                   "glb": "model/gltf-binary", "png": "image/png", "npy": "application/x-npy"}


def _io():
    return importlib.import_module("reconstruction.io")


def read_cloud(path: Path | str | bytes, *, format: str | None = None):
    """`reconstruction.io.read_cloud`: PointCloud or CloudFormatError naming the line/byte."""
    return _io().read_cloud(path, format=format)


def cloud_formats() -> tuple[str, ...]:
    """Cloud formats the reader accepts (lower-case extensions)."""
    try:
        io = _io()
    except ModuleNotFoundError:
        return _FALLBACK_CLOUD_FORMATS
    for name in ("CLOUD_FORMATS", "READ_FORMATS", "CLOUD_READERS", "READERS"):
        v = getattr(io, name, None)
        if v:
            return tuple(sorted(str(k).lower() for k in v))
    return _FALLBACK_CLOUD_FORMATS


def format_of_filename(filename: str | None) -> str | None:
    """The cloud format a filename's extension implies (``.txt`` -> xyz, ...); None if it implies none."""
    if not filename or "." not in filename:
        return None
    ext = "." + filename.rsplit(".", 1)[1].lower()
    try:
        table = getattr(_io(), "CLOUD_EXTENSIONS", None)
    except ModuleNotFoundError:
        table = None
    if table:
        return table.get(ext, ext[1:])
    return ext[1:]


def mesh_formats() -> tuple[str, ...]:
    return MESH_FORMATS


def media_type(fmt: str) -> str:
    try:
        media = getattr(_io(), "MEDIA_TYPES", {}) or {}
    except ModuleNotFoundError:
        media = {}
    return media.get(fmt) or _FALLBACK_MEDIA.get(fmt, "application/octet-stream")


def mesh_bytes(mesh, fmt: str, *, name: str | None = None) -> bytes:
    return _io().mesh_bytes(mesh, fmt, name=name)


def load_mesh(path: Path | str):
    """A stored PLY mesh as a trimesh.Trimesh (no processing, vertices kept as written)."""
    import trimesh

    return trimesh.load(str(path), file_type="ply", process=False, force="mesh")


def _pipeline():
    return importlib.import_module("reconstruction.pipeline")


def reconstruct(cloud, **params):
    return _pipeline().reconstruct(cloud, **params)


def build_field(cloud, **params):
    return _pipeline().build_field(cloud, **params)


def parameters() -> dict | None:
    """`reconstruction.pipeline.PARAMETERS` when the pipeline exists, else None."""
    try:
        return getattr(_pipeline(), "PARAMETERS", None)
    except Exception as exc:  # a missing or broken pipeline must not stop the service from starting
        logging.getLogger("service").warning("reconstruction.pipeline unavailable (%s: %s); using the "
                                             "documented parameter ranges", type(exc).__name__, exc)
        return None


def stages() -> tuple[str, ...]:
    """The pipeline's stage names in order (for overall progress), () when it publishes none."""
    return tuple(getattr(_pipeline(), "STAGES", ()))


def cloud_bounds(points):
    from reconstruction.fields import AABB

    return AABB.from_points(points)


def render(surface, bounds, *, width: int, height: int, azimuth: float, elevation: float,
           distance: float | None, fov: float, mode: str, fmt: str) -> bytes:
    """Ray-cast `surface` (Field or Trimesh) from an orbit camera around `bounds`; PNG or NPY bytes."""
    rc = importlib.import_module("reconstruction.raycast")
    cam = rc.Camera.orbit(bounds, azimuth=azimuth, elevation=elevation, distance=distance, fov_y=fov,
                          width=width, height=height)
    image = rc.render(surface, cam)
    if fmt == "npy":
        return rc.encode_npy(image)
    return rc.encode_png(image, mode=mode)
