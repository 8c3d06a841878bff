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
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

__all__ = ["ENV_VAR", "default_cache_dir", "configure", "cache_dir"]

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
