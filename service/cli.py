"""Entry point of the `recon` console script: the library's subcommands plus `serve`."""
from __future__ import annotations

import argparse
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
    from . import serve_command

    parser = argparse.ArgumentParser(prog="recon", description="Point-cloud surface reconstruction.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    serve_command.register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as exc:
        print(f"recon {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
