"""Every subcommand answers bad input with one line on stderr and exit code 2, never a traceback."""
from __future__ import annotations

import numpy as np
import pytest

from reconstruction import __version__
from reconstruction.cli import main
from reconstruction.cloud import PointCloud
from reconstruction.io import write_cloud


@pytest.fixture
def clouds(tmp_path):
    write_cloud(PointCloud(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])), tmp_path / "three.xyz")
    write_cloud(PointCloud(np.ones((100, 3))), tmp_path / "same.xyz")
    write_cloud(PointCloud(np.random.default_rng(0).normal(size=(100, 3))), tmp_path / "ok.xyz")
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat nonsense\n")
    return tmp_path


CASES = {
    "three points": (["reconstruct", "{d}/three.xyz", "-o", "{d}/m.ply"], "holds 3 points"),
    "identical points": (["reconstruct", "{d}/same.xyz", "-o", "{d}/m.ply"], "distinct points"),
    "bad PLY": (["reconstruct", "{d}/garbage.ply", "-o", "{d}/m.ply"], "PLY"),
    "missing file": (["reconstruct", "{d}/nope.ply", "-o", "{d}/m.ply"], "nope.ply"),
    # Reported before the (missing) cloud is read.
    "bad output extension": (["reconstruct", "{d}/nope.ply", "-o", "{d}/m.fbx"], "'fbx'"),
    "render a missing mesh": (["render", "{d}/nope.ply", "-o", "{d}/x.png"], "nope.ply"),
    "render too few points": (["render", "{d}/three.xyz", "-o", "{d}/x.png"], "holds 3 points"),
    "render identical points": (["render", "{d}/same.xyz", "-o", "{d}/x.png"], "distinct points"),
    "evaluate a missing mesh": (["evaluate", "{d}/nope.ply", "--truth", "sphere"], "nope.ply"),
    "evaluate an unknown truth": (["evaluate", "{d}/ok.xyz", "--truth", "nosuchshape"], "nosuchshape"),
    "sample an unknown shape": (["sample", "nosuchshape", "-o", "{d}/c.ply"], "nosuchshape"),
    "polygonize an unknown shape": (["polygonize", "nosuchshape", "-o", "{d}/c.ply"], "nosuchshape"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_and_exit_2(case, clouds, capsys):
    argv, needle = CASES[case]
    code = main([a.format(d=clouds) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()  # a progress line may come first
    assert "Traceback" not in err and sum("error" in line for line in lines) == 1, err
    assert lines[-1].startswith(f"recon {argv[0]}: error: ") and needle in lines[-1], err


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"recon {__version__}"


def test_reconstruct_help_gives_every_default(capsys):
    with pytest.raises(SystemExit):
        main(["reconstruct", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for shown in ("default wendland", "default geodesic", "density and noise (default auto)",
                  "thin walls or creases (default auto)", "(default 4)", "(default 8)", "(default 6)", "(default 512)"):
        assert shown in text, shown
    assert "default: None" not in text


@pytest.mark.slow
def test_evaluate_plot_draws_the_error_picture(tmp_path):
    """`recon evaluate --plot`: a PNG of the mesh coloured by distance (pyvista, off-screen) and the
    precision/recall curve (matplotlib); a bad extension is refused before anything is read."""
    import numpy as np
    from PIL import Image

    from reconstruction.polygonize import marching_cubes
    from reconstruction.shapes import get_shape

    mesh = marching_cubes(get_shape("torus"), resolution=40)
    path = tmp_path / "torus.ply"
    mesh.export(path)
    out = tmp_path / "error.png"
    assert main(["evaluate", str(path), "--truth", "torus", "--samples", "20000", "--plot", str(out)]) == 0
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape[0] > 400 and img.shape[1] > 800
    # The colour map: many distinct colours on the left half (the mesh), not one flat shade.
    left = img[:, : img.shape[1] // 2].reshape(-1, 3)
    colourful = left[(left.max(axis=1) - left.min(axis=1)) > 40]
    assert len(np.unique(colourful // 16, axis=0)) > 20
    assert main(["evaluate", str(path), "--truth", "torus", "--plot", str(tmp_path / "e.jpg")]) == 2


def test_help_imports_nothing_heavy():
    """`recon --help` builds every subcommand's parser without importing the fields, numba or
    scipy (the shape list of `recon sample --help` is made only when that help is printed)."""
    import subprocess
    import sys

    code = ("import sys, contextlib, io\n"
            "from service.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(['--help'])\n    except SystemExit:\n        pass\n"
            "print(sorted(m for m in ('numba', 'scipy', 'trimesh', 'reconstruction.fields', 'reconstruction.pipeline',"
            " 'fastapi', 'uvicorn') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
    sample_help = subprocess.run([sys.executable, "-m", "service.cli", "sample", "--help"], capture_output=True,
                                 text=True, timeout=120)
    assert "close_spheres" in sample_help.stdout  # the shape list is still there when asked for


def test_a_file_refused_for_its_header_imports_nothing_heavy(tmp_path):
    """`recon reconstruct bad.ply` answers from the header: numba (the readers' compiled loops),
    trimesh, scipy and the pipeline are imported only once a cloud is read whole (issue 11: a
    bad-file error as fast as --help)."""
    import subprocess
    import sys

    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n2\n3\n")
    code = ("import sys\n"
            "from service.cli import main\n"
            f"rc = main(['reconstruct', {str(bad)!r}, '-o', {str(tmp_path / 'm.ply')!r}])\n"
            "print(rc, sorted(m for m in ('numba', 'scipy', 'trimesh', 'reconstruction.fields', "
            "'reconstruction.pipeline', 'fastapi', 'uvicorn') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "2 []", (out.stdout, out.stderr)
    assert "no 'y' property" in out.stderr


def test_the_console_script_sets_the_collector_for_one_command_and_serve_is_left_alone(tmp_path):
    """`recon` is `service.cli:run`: a library command runs with COMMAND_GC_THRESHOLD and
    leaves its objects frozen for the exit (the interpreter's last collection skips them);
    `recon serve` keeps CPython's collector; `main`, called in-process, changes neither."""
    import subprocess
    import sys
    import tomllib
    from pathlib import Path

    from service.cli import COMMAND_GC_THRESHOLD

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert project["project"]["scripts"]["recon"] == "service.cli:run"
    out_ply = tmp_path / "s.ply"
    code = ("import gc, sys, contextlib, io\n"
            "from service.cli import main, run\n"
            "before = gc.get_threshold()\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    main(['sample', 'sphere', '--points', '200', '-o', {str(out_ply)!r}])\n"
            "print(gc.get_threshold() == before, gc.get_freeze_count() == 0)\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    rc = run(['sample', 'sphere', '--points', '200', '-o', {str(out_ply)!r}])\n"
            "print(rc)\n"
            "print(tuple(gc.get_threshold()), gc.get_freeze_count() > 0)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines[0] == "True True"  # main: the collector untouched
    assert lines[1] == "0" and out_ply.exists()
    assert lines[2] == f"{COMMAND_GC_THRESHOLD} True"
    serve = ("import gc, contextlib, io\nfrom service.cli import run\nbefore = gc.get_threshold()\n"
             "with contextlib.redirect_stdout(io.StringIO()):\n"
             "    try:\n        run(['serve', '--help'])\n    except SystemExit:\n        pass\n"
             "print(gc.get_threshold() == before, gc.get_freeze_count() == 0)\n")
    out = subprocess.run([sys.executable, "-c", serve], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "True True", (out.stdout, out.stderr)


def test_the_console_script_defers_numpys_f2py_and_testing_and_they_still_work_when_used(tmp_path):
    """`recon` (`run`) makes numpy.f2py and numpy.testing load lazily (COMMAND_DEFERRED_MODULES):
    scipy's array-API layer, which touches every name of numpy, leaves their code unrun; a
    program that does use them gets the real modules. `main`, called in-process, installs
    nothing."""
    import subprocess
    import sys

    out_ply = tmp_path / "s.ply"
    head = ("import sys, contextlib, io\n"
            "from service.cli import main, run, _DeferModules\n"
            "hooked = lambda: any(isinstance(f, _DeferModules) for f in sys.meta_path)\n")
    command = f"['sample', 'sphere', '--points', '200', '-o', {str(out_ply)!r}]"
    in_process = head + f"with contextlib.redirect_stdout(io.StringIO()):\n    main({command})\nprint(hooked())\n"
    script = (head + f"with contextlib.redirect_stdout(io.StringIO()):\n    rc = run({command})\n"
              "import scipy.spatial, numpy\n"
              "print(rc, hooked(), 'numpy.f2py.crackfortran' in sys.modules,\n"
              "      'numpy.testing._private.utils' in sys.modules, hasattr(numpy, 'f2py'))\n"
              "from numpy.testing import assert_allclose\n"
              "assert_allclose([1.0], [1.0])\n"
              "import numpy.f2py\n"
              "print(callable(numpy.f2py.run_main), 'numpy.f2py.crackfortran' in sys.modules)\n")
    lines = []
    for code in (in_process, script):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        lines += out.stdout.strip().splitlines()
    assert lines == ["False", "0 True False False True", "True True"], lines
