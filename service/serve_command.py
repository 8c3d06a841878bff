"""`recon serve`: run the HTTP service and its web page with uvicorn."""
from __future__ import annotations

import argparse
import os
import sys

__all__ = ["register", "serve", "KEEP_ALIVE_S"]

#: Seconds an idle keep-alive connection stays open (uvicorn's ``timeout_keep_alive``).
KEEP_ALIVE_S = 5


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="run the HTTP service and web page",
        description="Run the reconstruction service (uvicorn on service.main:create_app). Settings come from "
                    "RECON_* environment variables; these flags override them.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=8000, help="TCP port")
    p.add_argument("--data-dir", default=None, help="uploads, results and the job database (RECON_DATA_DIR; ./data)")
    p.add_argument("--workers", type=int, default=None,
                   help="reconstructions run at once, one process each (RECON_WORKERS; 1)")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=serve)


def _warn_if_cold() -> None:
    """Say so when the kernels are not compiled: the first jobs would compile them (minutes)."""
    from reconstruction.warmup import is_warm

    if not is_warm():
        print("recon serve: warning: the numba kernels are not compiled yet, so the first jobs will spend "
              "minutes compiling them; run `recon warmup` once before serving (./scripts/serve does)",
              file=sys.stderr, flush=True)


def serve(args) -> int:
    import uvicorn

    if args.workers is not None:
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        os.environ["RECON_WORKERS"] = str(args.workers)
    if args.data_dir is not None:
        os.environ["RECON_DATA_DIR"] = str(args.data_dir)
    if not 0 < args.port < 65536:
        raise ValueError(f"--port must be in 1..65535, got {args.port}")
    # The environment is the one channel into the factory (uvicorn calls create_app() itself).
    from .settings import Settings, get_settings

    from .slow_clients import guarded_protocol

    settings = Settings()  # fail here, with pydantic's message, on a bad RECON_* value
    _warn_if_cold()
    get_settings.cache_clear()
    # Slow clients: a request head must arrive within RECON_HEADER_TIMEOUT_S, a body may pause at
    # most RECON_BODY_TIMEOUT_S, an idle keep-alive connection is closed after KEEP_ALIVE_S.
    uvicorn.run("service.main:create_app", factory=True, host=args.host, port=args.port,
                log_level=args.log_level, timeout_graceful_shutdown=10, timeout_keep_alive=KEEP_ALIVE_S,
                http=guarded_protocol(settings.header_timeout_s, settings.body_timeout_s))
    return 0
