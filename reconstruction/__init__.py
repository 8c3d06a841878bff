"""Point-cloud surface reconstruction: geodesic weighted MLS surfaces over proximity graphs."""
from . import kernel_cache as _kernel_cache

__version__ = "0.1.0"

# Before any numba kernel is compiled or loaded: one on-disk cache for every entry point.
_kernel_cache.configure()
# Loading a cached kernel skips numba's registry refresh, which only compiling needs.
_kernel_cache.light_cache_loads()
