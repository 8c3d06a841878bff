"""Entry point of the `recon` console script: the library's subcommands plus `serve`."""
from __future__ import annotations

import sys

from reconstruction.cli import main as _main


def main(argv=None) -> int:
    return _main(argv, extra_modules=("service.serve_command",))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
