"""Imported once by the forkserver: what every job needs, so that each forked job process starts warm.

A module that fails to import is skipped here (the job then reports the error itself); the
forkserver would otherwise die on anything but ImportError.
"""
import importlib

for _name in ("numpy", "scipy.spatial", "trimesh", "numba", "reconstruction.io", "reconstruction.pipeline",
              "reconstruction.raycast", "service.library", "service.store", "service.files", "service.worker"):
    try:
        importlib.import_module(_name)
    except Exception:  # noqa: BLE001 - see the module docstring
        pass
