"""The README as a user runs it: its tables match the code, and its commands run as written.

The command-line block and the Python block run in a scratch folder holding the repository's
`sample_clouds/` (the README's examples name clouds that ship); the HTTP block runs against a
live server in tests/service/test_readme_http.py.
"""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def code_block(section: str, lang: str) -> str:
    """The first ```lang block after the heading `section`."""
    start = README.index(section)
    m = re.compile(rf"```{lang}\n(.*?)```", re.S).search(README, start)
    assert m, f"no {lang} block after {section!r}"
    return m.group(1)


def between(marker: str) -> str:
    m = re.search(rf"<!-- {marker}:[^>]*-->\n(.*?)\n<!-- /{marker} -->", README, re.S)
    assert m, f"README has no <!-- {marker} --> block"
    return m.group(1)


def test_the_parameter_table_is_the_parameter_object():
    from reconstruction.params import markdown_table

    assert between("parameters") == markdown_table()


def test_the_settings_table_is_the_settings():
    from service.settings import Settings, settings_table

    assert between("settings") == settings_table()
    assert all(f"`RECON_{name.upper()}`" in README for name in Settings.model_fields)


@pytest.fixture
def scratch(tmp_path):
    os.symlink(ROOT / "sample_clouds", tmp_path / "sample_clouds")
    return tmp_path


@pytest.mark.slow
def test_every_command_line_example_runs_as_written(scratch):
    recon = str(Path(sys.executable).with_name("recon"))
    ran = []
    for line in code_block("## Command line", "bash").splitlines():
        cmd = line.split("#", 1)[0].strip()
        if not cmd or cmd.startswith("recon serve"):  # serving is the HTTP test's
            continue
        argv = shlex.split(cmd)
        assert argv[0] == "recon", cmd
        r = subprocess.run([recon, *argv[1:]], cwd=scratch, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{cmd}\n{r.stderr[-2000:]}"
        assert "Traceback" not in r.stderr, cmd
        ran.append(cmd)
        for out in re.findall(r"(?:-o|--depth) (\S+)", cmd):
            assert (scratch / out).stat().st_size > 0, (cmd, out)
    assert len(ran) >= 8, ran


@pytest.mark.slow
def test_the_python_example_runs_as_written(scratch):
    code = code_block("## Python", "python")
    r = subprocess.run([sys.executable, "-c", code], cwd=scratch, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-2000:]
    assert (scratch / "plate.ply").stat().st_size > 0 and (scratch / "torus.png").stat().st_size > 0
