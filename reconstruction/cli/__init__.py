"""The `recon` command line: subcommands registered by the modules listed in COMMAND_MODULES.

Each module defines ``register(subparsers)`` adding its subcommands with
``set_defaults(func=handler)``; a handler takes the parsed args and returns
an exit code. `service.cli` adds `serve` on top (the library never imports
the service).
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = ("reconstruction.cli.shapes", "reconstruction.cli.reconstruct", "reconstruction.cli.evaluate",
                   "reconstruction.cli.warmup")


def build_parser(extra_modules=(), *, modules=None) -> argparse.ArgumentParser:
    """The `recon` parser with the subcommands of `modules` (default COMMAND_MODULES) and
    `extra_modules`."""
    from .. import __version__

    parser = argparse.ArgumentParser(prog="recon", description="Point-cloud surface reconstruction.")
    parser.add_argument("--version", action="version", version=f"recon {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in (*(COMMAND_MODULES if modules is None else modules), *extra_modules):
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None, *, extra_modules=(), modules=None) -> int:
    """Run one subcommand; every error the library reports becomes one line on stderr and
    exit code 2 (a bad value, a file that cannot be read or written, a cloud the
    reconstruction cannot use), never a traceback."""
    from ..errors import ReconstructionError

    parser = build_parser(extra_modules, modules=modules)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError, ReconstructionError) as exc:
        print(f"recon {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
