"""Where numba keeps the compiled kernels on disk: one per-user location for every entry point.

Every numba kernel of the library is compiled with ``cache=True``. Numba writes those
caches to ``$NUMBA_CACHE_DIR`` when it is set and otherwise next to each source file
(``__pycache__``), which for an installed package is often not writable and, for an
editable one, was not the directory the scripts used: the CLI from an activated venv,
the service and the tests then each compiled every kernel again (minutes on two cores).

So the package picks the location itself when ``NUMBA_CACHE_DIR`` is unset: the per-user
cache ``$XDG_CACHE_HOME/recon/numba`` (``~/.cache/recon/numba``), falling back to a
per-user folder in the temporary directory when the home is not writable. It is put into
the environment, so worker processes the service starts inherit the same folder.

Numba keys each cached kernel by the absolute folder and the content hash of its source
file (and the CPU), so several checkouts or installs share the folder without ever
loading each other's code.

This is the one place the library reads the environment: it chooses no behaviour, only
where numba's own cache lives (NUMBA_CACHE_DIR is numba's variable, read by numba).
This module imports nothing heavy: it runs on ``import reconstruction``.

It also makes loading a cached kernel cheaper (`light_cache_loads`): numba refreshes its
whole typing and lowering registries before every cache load, although only compiling
needs them; in a fresh process that first refresh is most of the first kernel's load.
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

__all__ = ["ENV_VAR", "default_cache_dir", "configure", "cache_dir", "kernel_sources", "load_cached_kernels",
           "light_cache_loads", "submodule_spec"]

#: numba's own variable for its on-disk cache.
ENV_VAR = "NUMBA_CACHE_DIR"


def default_cache_dir() -> Path:
    """The per-user cache folder used when NUMBA_CACHE_DIR is unset."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "recon" / "numba"


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return False
    return True


def configure() -> Path:
    """Make sure NUMBA_CACHE_DIR names a writable folder and return it.

    An explicit NUMBA_CACHE_DIR is kept as it is. Otherwise the per-user default (or a
    per-user folder under the temporary directory) is set, in ``os.environ`` (so child
    processes inherit it) and in numba's config if numba is already imported.
    """
    current = os.environ.get(ENV_VAR)
    if current:
        return Path(current)
    path = default_cache_dir()
    if not _writable(path):
        uid = os.getuid() if hasattr(os, "getuid") else "user"
        path = Path(tempfile.gettempdir()) / f"recon-numba-{uid}"
        path.mkdir(parents=True, exist_ok=True)
    os.environ[ENV_VAR] = str(path)
    if "numba.core.config" in sys.modules:  # numba read the environment before us
        sys.modules["numba.core.config"].CACHE_DIR = str(path)
    return path


def cache_dir() -> Path:
    """The folder numba caches the kernels in (after `configure`)."""
    return configure()


def kernel_sources() -> list[Path]:
    """The package's source files that define numba kernels (sorted), read as text: the
    warm-up's fingerprint hashes them, `load_cached_kernels` imports them."""
    package = Path(__file__).resolve().parent
    return [path for path in sorted(package.rglob("*.py")) if b"njit(" in path.read_bytes()]


def load_cached_kernels() -> int:
    """Load every kernel of the library that the disk cache holds, without running any;
    return how many signatures were loaded.

    A process that is forked many times (the service's forkserver) calls this once, so every
    job starts with its serial kernels in memory instead of loading them itself. Nothing
    runs, and parallel kernels are left out (see below), so no thread pool starts before
    the fork. It reads numba's cache index through numba's
    private cache objects (no public API lists a cache's signatures): best effort, any
    failure leaves that kernel to load on first use, as without this.
    """
    import importlib

    try:
        from numba.core.registry import CPUDispatcher
    except ImportError:  # pragma: no cover - numba is a dependency
        return 0
    # Every module that defines kernels, imported now (some are imported lazily on first use).
    package = Path(__file__).resolve().parent
    for path in kernel_sources():
        name = ".".join(("reconstruction",) + path.relative_to(package).with_suffix("").parts)
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - best effort, as below
            continue
    loaded = 0
    for name, module in list(sys.modules.items()):
        if not name.startswith("reconstruction.") or module is None:
            continue
        for obj in list(vars(module).values()):
            if not isinstance(obj, CPUDispatcher) or getattr(obj, "_cache", None) is None:
                continue
            if obj.targetoptions.get("parallel"):
                # Loading a parallel kernel starts numba's threading layer (GNU OpenMP here),
                # and a process using GNU OpenMP must not fork: the job would abort
                # ("fork() called from a process already using GNU OpenMP"). Those load in
                # the job.
                continue
            try:
                codegen = obj.targetctx.codegen()
                for key in obj._cache._cache_file._load_index():
                    sig = key[0]
                    # Only an entry this process can use (same CPU, same bytecode): a
                    # mismatch would compile here, which is exactly what must not happen.
                    if key == obj._cache._index_key(sig, codegen) and tuple(sig) not in obj.overloads:
                        obj.compile(sig)
                        loaded += 1
            except Exception:  # noqa: BLE001 - see the docstring: best effort
                continue
    return loaded


# -- Loading a cached kernel without numba's registry refresh -------------------------------
#
# Measured (numba 0.68, this 2-core machine, a fresh process, every kernel cached): the first
# cached kernel of a process took 0.20-0.30 s to load, the next ones 3-15 ms. The difference
# is `numba.core.caching.Cache.load_overload`, which calls ``target_context.refresh()``
# before reading the cache: the first refresh imports numba's whole lowering library
# (numpy's linalg, random, polynomials, typed containers, jitclass, ...) and builds a
# template for every @overload (about a thousand), ~0.15 s, and every later call walks the
# registries again. A cache load needs none of it: it rebuilds the compiled object code and
# its environment, and the object code links only against what the target context installs
# when it is created (the C helpers) and numba's runtime (NRT), which is initialised here as
# the refresh would. Compiling, on a cache miss, refreshes both contexts itself (numba's
# `CompilerBase.__init__`), so a process that compiles later still gets every registry.
# Numba's developers proposed the same deferral (numba PR #9806, "Only refresh
# target_context if objmode is used": object mode is the one case that needs the registries
# at load; no kernel of ours uses it).
#
# This replaces a private numba method, so it is guarded: it applies only when the method
# is still the three calls written above (refresh, then the guarded `_load_overload`), only
# for numba's CPU target and only for this package's own kernels (a program that imports
# us keeps numba's own loading for its kernels, object mode included); anything else goes
# to numba's method.

_LOAD_OVERLOAD_NAMES = ("refresh", "_guard_against_spurious_io_errors", "_load_overload")

#: The modules whose kernels load the light way: this package's.
_OWN_PREFIX = __name__.rpartition(".")[0] + "."


# While a kernel of ours loads, numba's "numba:llvm_lock" events are also left out. Numba
# registers a callback pair on llvmlite's lock (`numba.core.base._initialize_llvm_lock_event`)
# that broadcasts two events through `numba.core.event` on every LLVM C-API call, for the
# "llvm_lock" timer in a compile's metadata. A cache load makes ~280 such calls a kernel
# (rebuilding the library lists every function and global of its module, `_load_defined_symbols`):
# 9.5k calls and 19k events for the 34 loads of a 20k-point reconstruction, 0.03-0.06 s of
# their 0.3-0.4 s (6 pairs of fresh processes, with and without the swap). Only when the list
# holds numba's pair alone (anything else registered there, a profiler's, keeps its events);
# the load runs under numba's compiler lock, and the list object is swapped, not mutated.


def _numba_lock_events():
    """llvmlite's LLVM lock when its callbacks are numba's event pair alone, else None."""
    ffi = sys.modules.get("llvmlite.binding.ffi")
    lock = getattr(getattr(ffi, "lib", None), "_lock", None)
    callbacks = getattr(lock, "_cblist", None)
    if not isinstance(callbacks, list) or not callbacks:
        return None
    if not all(getattr(fn, "__module__", None) == "numba.core.base" for pair in callbacks for fn in pair):
        return None
    return lock


def _light_load_overload(original):
    def load_overload(self, sig, target_context):
        from numba.core.cpu import CPUContext
        from numba.core.runtime import rtsys

        module = getattr(getattr(self, "_py_func", None), "__module__", None) or ""
        if type(target_context) is not CPUContext or not module.startswith(_OWN_PREFIX):
            return original(self, sig, target_context)  # another target, or not our kernel
        rtsys.initialize(target_context)  # what the cached object code needs of the refresh
        lock = _numba_lock_events()
        if lock is not None:
            saved, lock._cblist = lock._cblist, []
        try:
            with self._guard_against_spurious_io_errors():
                return self._load_overload(sig, target_context)
        finally:
            if lock is not None:
                lock._cblist = saved

    load_overload.__doc__ = original.__doc__
    load_overload.__wrapped__ = original
    load_overload.recon_light = True
    return load_overload


def _patch_caching(module) -> bool:
    cache = getattr(module, "Cache", None)
    original = getattr(cache, "load_overload", None)
    if getattr(original, "recon_light", False):
        return True
    if getattr(getattr(original, "__code__", None), "co_names", None) != _LOAD_OVERLOAD_NAMES:
        return False  # numba changed: keep its method
    cache.load_overload = _light_load_overload(original)
    return True


def submodule_spec(fullname, path, target=None):
    """The spec the standard import would find for the submodule `fullname` of a package whose
    ``__path__`` is `path` (for import hooks that wrap its loader; None if there is none)."""
    from importlib.machinery import PathFinder

    return PathFinder.find_spec(fullname, path, target)


class _PatchCachingOnImport:
    """A one-shot import hook: when numba imports ``numba.core.caching``, patch it right after
    it runs. `import reconstruction` must not import numba itself (0.3 s; ``recon --help``)."""

    name = "numba.core.caching"

    def find_spec(self, fullname, path, target=None):
        if fullname != self.name:
            return None
        sys.meta_path.remove(self)
        spec = submodule_spec(fullname, path, target)
        if spec is None:
            return None
        loader = spec.loader
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_then_patch(module):
            exec_module(module)
            _patch_caching(module)

        loader.exec_module = exec_then_patch
        return spec


def light_cache_loads() -> None:
    """Make numba's cache loads skip the registry refresh (see above), now if numba's caching
    module is imported, else as soon as it is. Idempotent."""
    module = sys.modules.get(_PatchCachingOnImport.name)
    if module is not None:
        _patch_caching(module)
    elif not any(isinstance(f, _PatchCachingOnImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _PatchCachingOnImport())
