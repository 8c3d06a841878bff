"""Entry point of the `recon` console script: the library's subcommands plus `serve`."""
from __future__ import annotations

import gc
import importlib.util
import sys

from reconstruction.cli import main as _main
from reconstruction.kernel_cache import submodule_spec

SERVE_MODULE = "service.serve_command"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["serve"]:
        # `recon serve` parses only its own flags: the service starts even when a library
        # subcommand module fails to import (a job then reports the library's error).
        return _serve(argv)
    return _main(argv, extra_modules=(SERVE_MODULE,))


#: The console script's collector thresholds for one short command (not `serve`): CPython's
#: default (700, 10, 10) ran 263 young-generation passes over the 125k objects that numba and
#: scipy bring in, 0.17 s of a 2 s `recon reconstruct` of a 20k-point torus; with these 9
#: (0.09-0.12 s). A command's garbage is mostly arrays, freed by their reference counts.
#: mypy's command line tunes its own the same way (gc.set_threshold(200_000, 30, 30), mypy/main.py).
#: Measured on CPython 3.11 (the project's Python).
COMMAND_GC_THRESHOLD = (20_000, 10, 10)


#: numpy submodules a library command never uses, which the console script defers: scipy
#: (1.17) clones numpy's namespace for its array-API layer (`scipy._lib.array_api_compat.numpy`,
#: `clone_module`: a star import and a getattr of every name in dir(numpy)), and numpy's lazy
#: `__getattr__` then imports numpy.f2py (58 ms, its Fortran parser) and numpy.testing (30 ms:
#: unittest, importlib.metadata, email) into every `recon reconstruct` process. Deferred with the
#: standard library's `importlib.util.LazyLoader`: the module object exists at once and runs its
#: code on its first attribute access, so a command that does use one gets the real module.
#: Measured (farm-bench, 20 pairs of fresh processes, CPython 3.11, numpy 2.x, scipy 1.17):
#: `import reconstruction.pipeline` A/B wall 0.91; a whole `recon reconstruct` of 20k-30k points
#: 0.94-0.97 with the load change in `kernel_cache`. numpy.ma and numpy.polynomial are read
#: during the imports anyway, so deferring them gains nothing.
COMMAND_DEFERRED_MODULES = ("numpy.f2py", "numpy.testing")


class _DeferModules:
    """A meta-path finder: the modules in `names`, the first time anything imports them, get
    their usual spec with its loader wrapped in `importlib.util.LazyLoader`."""

    def __init__(self, names):
        self.names = frozenset(names)

    def find_spec(self, name, path=None, target=None):
        if name not in self.names:
            return None
        spec = submodule_spec(name, path, target)
        if spec is not None and spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = importlib.util.LazyLoader(spec.loader)
        return spec


def defer_unused_modules(names=COMMAND_DEFERRED_MODULES) -> None:
    """Make the not-yet-imported modules among `names` load lazily (see COMMAND_DEFERRED_MODULES).
    For one short process: `run` calls it, `main` does not."""
    todo = [n for n in names if n not in sys.modules]
    if todo and not any(isinstance(f, _DeferModules) for f in sys.meta_path):
        sys.meta_path.insert(0, _DeferModules(todo))


def run(argv=None) -> int:
    """The `recon` console script: `main`, with the collector set for one short process.

    A library subcommand runs with COMMAND_GC_THRESHOLD, and the objects left when it returns
    are frozen (`gc.freeze`): the interpreter's final collection then skips them. That
    collection walked every numba and scipy object once more and took 0.3-0.45 s of the
    process's exit after a reconstruction of 20k points (0.09 s with them frozen; measured from
    outside, after the command's last output). Memory goes back to the system at exit either
    way; the atexit handlers and module teardown run as before. `main` itself, which tests
    and other programs call in-process, leaves the collector alone. numpy's f2py and testing
    modules load only if used (COMMAND_DEFERRED_MODULES).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["serve"]:
        return main(argv)
    gc.set_threshold(*COMMAND_GC_THRESHOLD)
    defer_unused_modules()
    try:
        return main(argv)
    finally:
        gc.freeze()


def _serve(argv) -> int:
    return _main(argv, modules=(SERVE_MODULE,))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run())
