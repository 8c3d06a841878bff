"""The README's HTTP block, run as written (curl and bash) against a live `recon serve`."""
from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from service_server import ROOT, Server

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("curl") is None, reason="the README's HTTP example uses curl")]


def test_the_http_example_runs_as_written(tmp_path):
    readme = (ROOT / "README.md").read_text()
    start = readme.index("## HTTP API")
    block = re.compile(r"```bash\n(.*?)```", re.S).search(readme, start).group(1)
    assert "http://127.0.0.1:8000" in block
    (tmp_path / "sample_clouds").symlink_to(ROOT / "sample_clouds")
    server = Server(tmp_path / "data", fake=False).start()
    try:
        script = "set -euo pipefail\n" + block.replace("http://127.0.0.1:8000", server.url)
        r = subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
    finally:
        server.stop()
    assert (tmp_path / "mesh.glb").read_bytes()[:4] == b"glTF"
    assert (tmp_path / "view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert '"status":"succeeded"' in (tmp_path / "job.json").read_text()
