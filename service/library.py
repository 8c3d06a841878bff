"""The service's one door into the reconstruction library (imports are lazy: the server starts fast)."""
from __future__ import annotations

import importlib
from pathlib import Path

__all__ = ["read_cloud", "cloud_formats", "mesh_formats", "media_type", "mesh_bytes", "load_mesh",
           "reconstruct", "build_field", "render", "cloud_bounds", "stages", "sample_truth", "error_picture"]

MESH_FORMATS = ("ply", "obj", "stl", "off", "glb")


def _io():
    return importlib.import_module("reconstruction.io")


def read_cloud(path: Path | str | bytes, *, format: str | None = None, max_points: int | None = None):
    """`reconstruction.io.read_cloud`: PointCloud or CloudFormatError naming the line/byte;
    PointLimitError, before decoding, over `max_points`."""
    return _io().read_cloud(path, format=format, max_points=max_points)


def declared_points(path: Path | str, fmt: str | None = None) -> int | None:
    """The point count a cloud file's header declares (None for text clouds)."""
    return _io().declared_points(str(path), format=fmt)


def format_of_path(path: Path | str) -> str:
    """The cloud format of a stored file, from its first bytes."""
    with open(path, "rb") as fh:
        return _io().sniff_format(fh.read(65536))


def reconstruct_file(path, out_path=None, **kwargs):
    """A tiled reconstruction streamed from the file (`reconstruction.tiles.reconstruct_file`),
    its mesh streamed into the PLY `out_path` if given (the result's ``mesh_path``)."""
    return importlib.import_module("reconstruction.tiles").reconstruct_file(
        str(path), None if out_path is None else str(out_path), **kwargs)


def tiled_stages() -> tuple[str, ...]:
    return tuple(importlib.import_module("reconstruction.tiles").TILED_STAGES)


def cloud_formats() -> tuple[str, ...]:
    """Cloud formats the reader accepts (lower-case extensions)."""
    return tuple(sorted(_io().CLOUD_FORMATS))


def format_of_filename(filename: str | None) -> str | None:
    """The cloud format a filename's extension implies (``.txt`` -> xyz, ...); None if it implies none."""
    if not filename or "." not in filename:
        return None
    ext = "." + filename.rsplit(".", 1)[1].lower()
    return _io().CLOUD_EXTENSIONS.get(ext, ext[1:])


def mesh_formats() -> tuple[str, ...]:
    return MESH_FORMATS


def media_type(fmt: str) -> str:
    return {**_io().MEDIA_TYPES, "png": "image/png", "npy": "application/x-npy"}.get(fmt, "application/octet-stream")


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


def sample_truth(sidecar: dict):
    """The exact surface of a sample cloud from its JSON sidecar (``shape`` and ``params``), or None."""
    if not isinstance(sidecar, dict) or not isinstance(sidecar.get("shape"), str):
        return None
    shapes = importlib.import_module("reconstruction.shapes")
    try:
        return shapes.get_shape(sidecar["shape"], **(sidecar.get("params") or {}))
    except (KeyError, TypeError, ValueError):
        return None


def error_picture(mesh, truth, path) -> None:
    """`reconstruction.plots.error_figure`: the mesh coloured by its distance to `truth`, and the
    precision/recall curves, as a PNG at `path`."""
    importlib.import_module("reconstruction.plots").error_figure(mesh, truth, path, n_samples=50_000)


def stages() -> tuple[str, ...]:
    """The pipeline's stage names in order (for overall progress)."""
    return tuple(_pipeline().STAGES)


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
