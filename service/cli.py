"""Entry point of the `recon` console script: the library's subcommands plus `serve`."""
from __future__ import annotations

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


def _serve(argv) -> int:
    return _main(argv, modules=(SERVE_MODULE,))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
