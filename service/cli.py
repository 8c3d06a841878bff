"""Entry point of the `recon` console script: the library's subcommands plus `serve`."""
from __future__ import annotations

import gc
import sys

from reconstruction.cli import main as _main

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


def run(argv=None) -> int:
    """The `recon` console script: `main`, with the collector set for one short process.

    A library subcommand runs with COMMAND_GC_THRESHOLD, and the objects left when it returns
    are frozen (`gc.freeze`): the interpreter's final collection then skips them. That
    collection walked every numba and scipy object once more and took 0.3-0.45 s of the
    process's exit after a reconstruction of 20k points (0.09 s with them frozen; measured from
    outside, after the command's last output). Memory goes back to the system at exit either
    way; the atexit handlers and module teardown run as before. `main` itself, which tests
    and other programs call in-process, leaves the collector alone.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["serve"]:
        return main(argv)
    gc.set_threshold(*COMMAND_GC_THRESHOLD)
    try:
        return main(argv)
    finally:
        gc.freeze()


def _serve(argv) -> int:
    return _main(argv, modules=(SERVE_MODULE,))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run())
