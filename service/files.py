"""The data directory: where uploads and results live, and how they are written (atomically)."""
from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path

__all__ = ["DataDir", "atomic_write"]


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a reader sees the old file or the whole new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.part")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class DataDir:
    """Layout: ``jobs/<id>/cloud.<fmt>`` (the upload), ``jobs/<id>/mesh.<fmt>`` (results), ``tmp/``.

    Parameters
    ----------
    root : path
        The data directory (RECON_DATA_DIR); created if missing.
    """

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self.jobs = self.root / "jobs"
        self.tmp = self.root / "tmp"
        self.jobs.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)

    def job_dir(self, job_id: str) -> Path:
        return self.jobs / job_id

    def upload_path(self, job_id: str, fmt: str | None) -> Path:
        return self.job_dir(job_id) / f"cloud.{fmt or 'bin'}"

    def find_upload(self, job_id: str) -> Path | None:
        hits = sorted(self.job_dir(job_id).glob("cloud.*"))
        return hits[0] if hits else None

    def mesh_path(self, job_id: str, fmt: str = "ply") -> Path:
        return self.job_dir(job_id) / f"mesh.{fmt}"

    def temp_path(self, suffix: str = ".part") -> Path:
        return self.tmp / f"{uuid.uuid4().hex}{suffix}"

    def adopt(self, tmp: Path, job_id: str, fmt: str | None) -> Path:
        """Move a complete temporary upload to its job's place (one rename: all or nothing)."""
        dest = self.upload_path(job_id, fmt)
        dest.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, dest)
        return dest

    def remove_job(self, job_id: str) -> None:
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)

    def sweep_orphans(self, known_ids: set[str], *, older_than_s: float = 3600.0) -> list[str]:
        """Delete job folders without a row and temporary files, both older than `older_than_s`.

        The age guard keeps an upload that is between its rename and its row insert.
        Returns the removed job ids.
        """
        removed = []
        cutoff = time.time() - older_than_s
        for d in self.jobs.iterdir():
            try:
                old = d.stat().st_mtime < cutoff
            except FileNotFoundError:
                continue
            if d.is_dir() and d.name not in known_ids and old:
                shutil.rmtree(d, ignore_errors=True)
                removed.append(d.name)
        for f in self.tmp.iterdir():
            try:
                if f.stat().st_mtime < cutoff:
                    f.unlink()
            except FileNotFoundError:
                pass
        return removed
