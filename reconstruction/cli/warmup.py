"""`recon warmup`: compile every numba kernel into the on-disk cache (the set-up runs it)."""
from __future__ import annotations


def register(subparsers) -> None:
    from .. import warmup

    p = subparsers.add_parser("warmup", help="compile every numba kernel once (set-up does this)",
                              description=warmup.__doc__.split("\n\n")[0])
    warmup.add_arguments(p)
    p.set_defaults(func=warmup.run_cli)
