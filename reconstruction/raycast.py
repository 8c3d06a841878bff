"""Cameras, ray casting of Fields and meshes into depth / normal / shaded images, and their PNG / NPY encodings."""
from __future__ import annotations

import io
import numbers
import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ._validate import as_vector, choice, integer, positive
from .fields.base import ray_box

__all__ = ["Camera", "Render", "render", "encode_png", "encode_npy", "write_png", "write_npy", "read_depth_png"]

_PNG_MODES = ("shaded", "depth", "normal")
_MAX_COUNT = 65535
_RAY_CHUNK = 16384


def _fov(x, *, name: str = "fov_y") -> float:
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise TypeError(f"{name} must be a real number of degrees, got {type(x).__name__}")
    v = float(x)
    if not (np.isfinite(v) and 0.0 < v < 180.0):
        raise ValueError(f"{name} must be in (0, 180) degrees, got {x!r}")
    return v


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: rays from `eye` through the pixel centres of a `width` x `height` image.

    Parameters
    ----------
    eye : (3,) float
        Centre of projection.
    target : (3,) float
        Point seen at the image centre; must differ from `eye`.
    up : (3,) float
        Rough up direction of the image; must not be parallel to ``target - eye``.
        It is orthogonalised against the view direction.
    fov_y : float
        Vertical field of view in degrees, in (0, 180). Typical 30-60.
    width, height : int
        Image size in pixels (> 0); pixels are square.

    Raises
    ------
    TypeError
        If a size is not an integer or fov_y not a number.
    ValueError
        If an argument is out of range, naming it.
    """

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov_y: float
    width: int
    height: int

    def __post_init__(self) -> None:
        eye = as_vector(self.eye, name="eye")
        target = as_vector(self.target, name="target")
        up = as_vector(self.up, name="up")
        view = target - eye
        dist = float(np.linalg.norm(view))
        if not dist > 0:
            raise ValueError(f"target must differ from eye, got both {eye.tolist()}")
        nup = float(np.linalg.norm(up))
        if not nup > 0:
            raise ValueError(f"up must be non-zero, got {up.tolist()}")
        sin = float(np.linalg.norm(np.cross(view / dist, up / nup)))
        if sin < 1e-9:
            raise ValueError(f"up must not be parallel to the view direction target - eye = {view.tolist()}, "
                             f"got {up.tolist()}")
        object.__setattr__(self, "eye", _frozen(eye))
        object.__setattr__(self, "target", _frozen(target))
        object.__setattr__(self, "up", _frozen(up))
        object.__setattr__(self, "fov_y", _fov(self.fov_y))
        object.__setattr__(self, "width", integer(self.width, name="width", minimum=1))
        object.__setattr__(self, "height", integer(self.height, name="height", minimum=1))

    @classmethod
    def orbit(cls, bounds, *, azimuth: float = 30.0, elevation: float = 20.0, distance: float | None = None,
              fov_y: float = 40.0, width: int = 640, height: int = 480) -> "Camera":
        """A camera on a sphere around the centre of `bounds`, looking at it, z up.

        Parameters
        ----------
        bounds : AABB or (lo, hi)
            Box to look at (finite).
        azimuth : float, default 30
            Degrees about +z, from +x towards +y.
        elevation : float, default 20
            Degrees above the xy-plane, in (-90, 90).
        distance : float, optional
            Distance from the box centre. Default frames the box: its bounding
            sphere just fits in the narrower of the two fields of view,
            distance = R / sin(fov / 2).
        fov_y, width, height
            As for `Camera`.
        """
        lo = as_vector(bounds[0], name="bounds lo")
        hi = as_vector(bounds[1], name="bounds hi")
        if np.any(hi < lo):
            raise ValueError(f"bounds must have hi >= lo, got lo={lo.tolist()}, hi={hi.tolist()}")
        el = float(elevation)
        if not (np.isfinite(el) and -90.0 < el < 90.0):
            raise ValueError(f"elevation must be in (-90, 90) degrees, got {elevation!r}")
        az = float(azimuth)
        if not np.isfinite(az):
            raise ValueError(f"azimuth must be finite, got {azimuth!r}")
        fov = _fov(fov_y)
        w, h = integer(width, name="width", minimum=1), integer(height, name="height", minimum=1)
        centre = 0.5 * (lo + hi)
        if distance is None:
            radius = 0.5 * float(np.linalg.norm(hi - lo))
            half_y = np.radians(fov) / 2
            half_x = np.arctan(np.tan(half_y) * w / h)
            distance = max(radius, 1e-12) / np.sin(min(half_y, half_x))
        else:
            distance = positive(distance, name="distance")
        a, e = np.radians(az), np.radians(el)
        offset = distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        return cls(centre + offset, centre, (0.0, 0.0, 1.0), fov, w, h)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit (right, up, forward) vectors of the image: right x up = -forward (right-handed, looking along forward)."""
        forward = self.target - self.eye
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return right, up, forward

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins (H*W, 3) and unit directions (H*W, 3) through the pixel centres, row-major, row 0 at the top.

        Pixel (i, j) looks along forward + x right + y up with
        x = (2 (j + 0.5) / W - 1) tan(fov_y / 2) W / H and y = (1 - 2 (i + 0.5) / H) tan(fov_y / 2).
        """
        right, up, forward = self.basis()
        t = np.tan(np.radians(self.fov_y) / 2)
        x = (2.0 * (np.arange(self.width) + 0.5) / self.width - 1.0) * t * self.width / self.height
        y = (1.0 - 2.0 * (np.arange(self.height) + 0.5) / self.height) * t
        d = forward + x[None, :, None] * right + y[:, None, None] * up
        d = d.reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(self.eye, d.shape).copy()
        return o, d


class Render(NamedTuple):
    """A ray-cast image.

    Attributes
    ----------
    depth : (H, W) float64
        Distance t along each pixel's unit ray from the eye to the first hit
        (a range, not a z-buffer value); inf where the ray misses.
    normal : (H, W, 3) float64
        Outward unit surface normal at the hit; NaN where the ray misses.
    shaded : (H, W) float64
        ambient + (1 - ambient) max(0, n . l) at hits, in [0, 1]; 0 on the background.
    """

    depth: np.ndarray
    normal: np.ndarray
    shaded: np.ndarray


def _cast_field(field, o, d, workers, progress=None):
    t = np.full(o.shape[0], np.inf)
    n = np.full(o.shape, np.nan)
    # Only rays that meet the bounds can hit; the field never sees the others.
    tn, tf = ray_box(o, d, field.bounds)
    live = np.flatnonzero((tf >= np.maximum(tn, 0.0)) & ~np.isnan(tn))
    if live.size == 0:
        return t, n
    # Chunks keep the intersectors' temporaries in cache (a CSG tree makes many per ray)
    # and give the threads work; numpy releases the GIL in the heavy calls.
    chunks = [live[i:i + _RAY_CHUNK] for i in range(0, live.size, _RAY_CHUNK)]

    def cast(rows):
        hits = field.intersect(o[rows], d[rows])
        t[rows] = hits.t
        n[rows] = hits.normal

    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=min(n_workers, len(chunks))) if n_workers > 1 and len(chunks) > 1 \
            else nullcontext() as pool:
        for k, _ in enumerate(pool.map(cast, chunks) if pool is not None else map(cast, chunks)):
            if progress is not None:
                progress((k + 1) / len(chunks))
    return t, n


def _cast_mesh(mesh, o, d):
    import open3d as o3d

    t = np.full(o.shape[0], np.inf)
    n = np.full(o.shape, np.nan)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if faces.shape[0] == 0:
        return t, n
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    rays = np.ascontiguousarray(np.concatenate([o, d], axis=1), dtype=np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    hit = np.isfinite(t_hit) & (prim >= 0) & (prim < faces.shape[0])
    t[hit] = t_hit[hit]
    if hit.any():
        # Shading normal: the vertex normals interpolated with the hit's barycentric
        # coordinates (p = (1 - u - v) v0 + u v1 + v v2), falling back to the face normal.
        uv = ans["primitive_uvs"].numpy().astype(np.float64)[hit]
        tri = faces[prim[hit]]
        vn = np.asarray(mesh.vertex_normals, dtype=np.float64)
        w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        nn = np.einsum("ik,ikj->ij", w, vn[tri])
        length = np.linalg.norm(nn, axis=1, keepdims=True)
        fn = np.asarray(mesh.face_normals, dtype=np.float64)[prim[hit]]
        with np.errstate(invalid="ignore", divide="ignore"):
            nn = np.where(length > 1e-12, nn / length, fn)
        n[hit] = nn
    return t, n


def render(surface, camera: Camera, *, ambient: float = 0.15, light=None, workers: int | None = None,
           progress=None) -> Render:
    """Ray-cast `surface` through every pixel of `camera`.

    Parameters
    ----------
    surface : Field or trimesh.Trimesh
        A Field is cast through ``surface.intersect`` (only rays that meet its
        bounds); a mesh through Open3D's RaycastingScene (float32; its shading
        normals are the interpolated vertex normals).
    camera : Camera
        Image geometry.
    ambient : float, default 0.15
        Brightness of a surface turned away from the light, in [0, 1].
    light : (3,) float, optional
        Direction from the surface towards a distant light. Default: a
        headlight, l = -d for each pixel's ray direction d.
    progress : callable(fraction), optional
        Called as chunks of rays are cast into a Field (from this thread).
    workers : int, optional
        Threads casting chunks of rays into a Field; default ``os.cpu_count()``.

    Returns
    -------
    Render
        ``depth`` (H, W): distance t along the unit ray, inf on a miss;
        ``normal`` (H, W, 3): outward unit normal, NaN on a miss;
        ``shaded`` (H, W): ambient + (1 - ambient) max(0, n . l), 0 on a miss.

    Raises
    ------
    TypeError
        If `surface` is neither a Field nor a trimesh.Trimesh, or `camera` is not a Camera.
    ValueError
        If `ambient` is outside [0, 1] or `light` is zero or not a 3-vector.
    """
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
    ambient = positive(ambient, name="ambient", allow_zero=True)
    if ambient > 1:
        raise ValueError(f"ambient must be in [0, 1], got {ambient!r}")
    if light is not None:
        light = as_vector(light, name="light")
        ln = float(np.linalg.norm(light))
        if ln == 0:
            raise ValueError("light must be a non-zero direction, got [0, 0, 0]")
        light = light / ln
    if workers is not None:
        workers = integer(workers, name="workers", minimum=1)
    o, d = camera.rays()
    if hasattr(surface, "intersect") and hasattr(surface, "bounds"):
        t, n = _cast_field(surface, o, d, workers, progress)
    elif hasattr(surface, "faces") and hasattr(surface, "vertices"):
        t, n = _cast_mesh(surface, o, d)
    else:
        raise TypeError(f"surface must be a Field or a trimesh.Trimesh, got {type(surface).__name__}")
    hit = np.isfinite(t)
    lvec = -d if light is None else np.broadcast_to(light, d.shape)
    with np.errstate(invalid="ignore"):
        lambert = np.maximum(np.einsum("ij,ij->i", np.where(hit[:, None], n, 0.0), lvec), 0.0)
    shaded = np.where(hit, np.clip(ambient + (1.0 - ambient) * lambert, 0.0, 1.0), 0.0)
    n = np.where(hit[:, None], n, np.nan)
    shape = (camera.height, camera.width)
    return Render(t.reshape(shape), n.reshape(shape + (3,)), shaded.reshape(shape))


# ---------------------------------------------------------------- encoders

def _check_render(r) -> Render:
    if not isinstance(r, Render):
        raise TypeError(f"render must be a Render, got {type(r).__name__}")
    return r


def _depth_counts(depth: np.ndarray, depth_scale, depth_offset) -> tuple[np.ndarray, float, float]:
    """16-bit counts with depth = depth_offset + count * depth_scale for count >= 1; count 0 = miss."""
    hit = np.isfinite(depth)
    if depth_scale is None:
        if hit.any():
            dmin, dmax = float(depth[hit].min()), float(depth[hit].max())
            depth_scale = (dmax - dmin) / (_MAX_COUNT - 1) if dmax > dmin else max(abs(dmin), 1.0) * 1e-4
            if depth_offset is None:
                depth_offset = dmin - depth_scale
        else:
            depth_scale = 1.0
    depth_scale = positive(depth_scale, name="depth_scale")
    if depth_offset is None:
        depth_offset = 0.0
    if isinstance(depth_offset, bool) or not isinstance(depth_offset, numbers.Real) or not np.isfinite(depth_offset):
        raise ValueError(f"depth_offset must be a finite number, got {depth_offset!r}")
    depth_offset = float(depth_offset)
    counts = np.zeros(depth.shape, dtype=np.int64)
    if hit.any():
        c = np.rint((depth[hit] - depth_offset) / depth_scale)
        if c.min() < 1 or c.max() > _MAX_COUNT:
            raise ValueError(f"depth in [{depth[hit].min():.6g}, {depth[hit].max():.6g}] does not fit 16 bits with "
                             f"depth_scale={depth_scale!r}, depth_offset={depth_offset!r} (counts 1..{_MAX_COUNT})")
        counts[hit] = c.astype(np.int64)
    return counts.astype(np.uint16), depth_scale, depth_offset


def encode_png(render: Render, *, mode: str = "shaded", depth_scale: float | None = None,
               depth_offset: float | None = None) -> bytes:
    """Encode a render as PNG bytes.

    Parameters
    ----------
    render : Render
    mode : {"shaded", "depth", "normal"}, default "shaded"
        "shaded": 8-bit grey, round(255 shaded). "normal": 8-bit RGB,
        round(255 (n + 1) / 2), black on a miss. "depth": 16-bit grey counts
        with depth = depth_offset + count * depth_scale, count 0 on a miss; the
        two numbers are written as PNG text chunks "depth_scale" and
        "depth_offset" (read back by `read_depth_png`).
    depth_scale : float, optional
        Depth units per count (e.g. 0.001 for millimetre counts of metre
        depths). Default: the hit range spread over counts 1..65535.
    depth_offset : float, optional
        Depth at count 0 (never written: 0 marks a miss). Default: one step
        below the nearest hit with the default scale, else 0.

    Raises
    ------
    ValueError
        For an unknown mode, or depths that do not fit 16 bits with the given scale and offset.
    """
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    r = _check_render(render)
    choice(mode, name="mode", allowed=_PNG_MODES)
    buf = io.BytesIO()
    if mode == "shaded":
        grey = np.rint(np.clip(np.nan_to_num(r.shaded, nan=0.0), 0.0, 1.0) * 255).astype(np.uint8)
        Image.fromarray(grey).save(buf, format="PNG")
    elif mode == "normal":
        n = np.nan_to_num(r.normal, nan=0.0)
        rgb = np.rint((np.clip(n, -1.0, 1.0) + 1.0) * 127.5).astype(np.uint8)
        rgb[~np.isfinite(r.depth)] = 0
        Image.fromarray(rgb).save(buf, format="PNG")
    else:
        counts, scale, offset = _depth_counts(np.asarray(r.depth, dtype=np.float64), depth_scale, depth_offset)
        info = PngInfo()
        info.add_text("depth_scale", repr(scale))
        info.add_text("depth_offset", repr(offset))
        info.add_text("depth_encoding", "depth = depth_offset + count * depth_scale for count >= 1; count 0 = no hit")
        Image.fromarray(counts).save(buf, format="PNG", pnginfo=info)
    return buf.getvalue()


def read_depth_png(source) -> np.ndarray:
    """Decode a 16-bit depth PNG written by `encode_png(mode="depth")`: (H, W) float64, inf on a miss.

    Parameters
    ----------
    source : bytes or str or os.PathLike
        The PNG bytes or a path to them.

    Raises
    ------
    ValueError
        If the image is not 16-bit grey or lacks the depth_scale / depth_offset text chunks.
    """
    from PIL import Image

    data = bytes(source) if isinstance(source, (bytes, bytearray, memoryview)) else None
    with Image.open(io.BytesIO(data) if data is not None else os.fspath(source)) as img:
        img.load()
        text = dict(getattr(img, "text", {}) or {})
        text.update({k: v for k, v in img.info.items() if isinstance(v, str)})
        if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise ValueError(f"depth PNG must be 16-bit grey, got mode {img.mode!r}")
        counts = np.asarray(img).astype(np.int64)
    for key in ("depth_scale", "depth_offset"):
        if key not in text:
            raise ValueError(f"depth PNG has no {key!r} text chunk; it was not written by encode_png(mode='depth')")
    scale, offset = float(text["depth_scale"]), float(text["depth_offset"])
    return np.where(counts > 0, offset + counts * scale, np.inf)


def encode_npy(render: Render) -> bytes:
    """The depth image as .npy bytes: (H, W) float32, inf on a miss."""
    r = _check_render(render)
    buf = io.BytesIO()
    np.save(buf, np.asarray(r.depth, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


def write_png(render: Render, path, **kwargs) -> None:
    """Write `encode_png(render, **kwargs)` to `path`."""
    data = encode_png(render, **kwargs)
    with open(path, "wb") as fh:
        fh.write(data)


def write_npy(render: Render, path) -> None:
    """Write `encode_npy(render)` to `path`."""
    data = encode_npy(render)
    with open(path, "wb") as fh:
        fh.write(data)
