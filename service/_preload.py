"""Imported once by the forkserver: what every job needs, so that each forked job process starts warm.

Modules first, then the compiled kernels the disk cache holds (loaded, not run: see
`reconstruction.kernel_cache.load_cached_kernels`), so a job does not spend its first
second loading them.

A module that fails to import is skipped here (the job then reports the error itself); the
forkserver would otherwise die on anything but ImportError.
"""
import importlib

for _name in ("numpy", "scipy.spatial", "trimesh", "numba", "reconstruction.io", "reconstruction.pipeline",
              "reconstruction.raycast", "open3d", "PIL.Image", "service.library", "service.store", "service.files", "service.worker",
              "service.offload", "service.tasks"):
    try:
        importlib.import_module(_name)
    except Exception:  # noqa: BLE001 - see the module docstring
        pass

try:
    from reconstruction.kernel_cache import load_cached_kernels

    load_cached_kernels()
except Exception:  # noqa: BLE001 - see the module docstring
    pass
