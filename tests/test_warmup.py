"""The kernel cache location and the warm-up: one cache for every entry point, no compiling after set-up."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numba as nb
import numpy as np
import pytest

from reconstruction import warmup
from reconstruction.kernel_cache import default_cache_dir

ROOT = Path(__file__).resolve().parent.parent


def _python(code: str, env: dict, cwd=ROOT) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=cwd, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def _env_without_cache(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(extra)
    return env


def test_the_package_picks_the_per_user_cache_when_numba_cache_dir_is_unset(tmp_path):
    env = _env_without_cache(XDG_CACHE_HOME=str(tmp_path))
    got = _python("import os, reconstruction, numba; print(os.environ['NUMBA_CACHE_DIR'], numba.config.CACHE_DIR)",
                  env).split()
    assert got == [str(tmp_path / "recon" / "numba")] * 2
    # numba imported first (it read the environment before us): its config follows too.
    got = _python("import numba, reconstruction; print(numba.config.CACHE_DIR)", env)
    assert got == str(tmp_path / "recon" / "numba")
    # Without XDG_CACHE_HOME: ~/.cache/recon/numba.
    env = _env_without_cache(HOME=str(tmp_path / "home"))
    assert _python("import reconstruction, os; print(os.environ['NUMBA_CACHE_DIR'])", env) == \
        str(tmp_path / "home" / ".cache" / "recon" / "numba")


def test_an_explicit_numba_cache_dir_is_kept(tmp_path):
    env = _env_without_cache(NUMBA_CACHE_DIR=str(tmp_path / "mine"), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert _python("import reconstruction, numba; print(numba.config.CACHE_DIR)", env) == str(tmp_path / "mine")


def test_an_unwritable_home_falls_back_to_a_temporary_folder(tmp_path):
    home = tmp_path / "ro"
    home.mkdir()
    (home / ".cache").write_text("a file where the cache folder would go")
    env = _env_without_cache(HOME=str(home), TMPDIR=str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    got = Path(_python("import reconstruction, os; print(os.environ['NUMBA_CACHE_DIR'])", env))
    assert got.parent == tmp_path / "tmp" and got.name.startswith("recon-numba-") and got.is_dir()


def test_default_cache_dir_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "recon" / "numba"


def test_compiled_during_sees_a_compile_and_not_a_second_call():
    @nb.njit
    def twice(x):
        return 2 * x

    first = warmup.compiled_during(lambda: twice(1.5), prefix=__name__)
    assert first == [f"{__name__}.{twice.py_func.__qualname__}"]
    assert warmup.compiled_during(lambda: twice(2.5), prefix=__name__) == []
    assert warmup.compiled_during(lambda: twice(np.int64(2)), prefix=__name__) == first  # a new signature


def test_the_stamp_names_this_code_and_lies_in_the_cache():
    stamp = warmup.stamp_path()
    assert stamp.parent.parent == Path(os.environ["NUMBA_CACHE_DIR"])
    assert stamp.name == warmup.fingerprint() + ".json" and len(warmup.fingerprint()) == 24
    assert warmup.is_warm()  # tests/conftest.py warmed the cache before the first test


@pytest.mark.slow
def test_after_the_warm_up_a_users_first_cli_run_compiles_nothing(tmp_path):
    """A fresh process, as a user's first `recon` commands after set-up: a noisy scan file
    reconstructed with defaults, its mesh evaluated and rendered, the cloud's own MLS surface
    ray cast. Every kernel must come from the cache."""
    from reconstruction.io import write_cloud
    from reconstruction.scanner import sample_surface
    from reconstruction.shapes import get_shape

    cloud = sample_surface(get_shape("torus"), 8000, noise=0.01, outliers=0.005, rng=5)
    write_cloud(cloud, tmp_path / "scan.ply")
    code = f"""
        from reconstruction.cli import main
        from reconstruction.warmup import compiled_during
        d = {str(tmp_path)!r}
        def run():
            assert main(["reconstruct", d + "/scan.ply", "-o", d + "/mesh.ply", "--quiet"]) == 0
            assert main(["evaluate", d + "/mesh.ply", "--truth", "torus", "--samples", "5000"]) == 0
            assert main(["render", d + "/mesh.ply", "-o", d + "/mesh.png", "--width", "64", "--height", "48"]) == 0
            assert main(["render", d + "/scan.ply", "-o", d + "/mls.png", "--width", "64", "--height", "48"]) == 0
        print("COMPILED", compiled_during(run))
    """
    out = _python(code, dict(os.environ))
    assert out.splitlines()[-1] == "COMPILED []"


@pytest.mark.slow
def test_after_load_cached_kernels_a_forked_job_loads_no_serial_kernel_and_runs():
    """What the service's forkserver does before forking jobs: a forked child then
    reconstructs (parallel kernels included: the parent started no OpenMP) and loads none
    of the serial kernels from disk."""
    code = """
        import os, sys
        import numpy as np
        import reconstruction.io, reconstruction.pipeline, reconstruction.raycast
        from numba.core.registry import CPUDispatcher
        from reconstruction.cloud import PointCloud
        from reconstruction.kernel_cache import load_cached_kernels
        from reconstruction.pipeline import reconstruct
        from reconstruction.warmup import compiled_during

        def serial_disk_loads():
            return sum(sum(o._cache_hits.values()) for n, m in list(sys.modules.items())
                       if n.startswith("reconstruction.") for o in vars(m).values()
                       if isinstance(o, CPUDispatcher) and not o.targetoptions.get("parallel"))

        n = load_cached_kernels()
        before = serial_disk_loads()
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            p = np.random.default_rng(1).normal(size=(1500, 3))
            p /= np.linalg.norm(p, axis=1, keepdims=True)
            compiled = compiled_during(lambda: reconstruct(PointCloud(p), resolution=32))
            os.write(w, f"{serial_disk_loads() - before} {compiled}".encode())
            os._exit(0)
        os.close(w)
        _, status = os.waitpid(pid, 0)
        print(n, os.WEXITSTATUS(status) if os.WIFEXITED(status) else -1, os.read(r, 10000).decode())
    """
    n, status, loads, compiled = _python(code, dict(os.environ)).splitlines()[-1].split(" ", 3)
    assert int(n) >= 15 and status == "0" and int(loads) == 0 and compiled == "[]", (n, status, loads, compiled)



_FOREIGN_KERNEL = """
import numba as nb


@nb.njit(cache=True)
def serial_sum(x):
    return x.sum()
"""


def test_our_cached_kernels_load_without_numbas_registries_and_compiling_still_gets_them(tmp_path):
    """`kernel_cache.light_cache_loads`: a fresh process loads this package's cached kernels
    (serial and parallel) without numba's lowering registries and they give the right answers;
    a function compiled afterwards in the same process still finds every registry (np.linalg,
    np.random). The controls: numba's own load (the hook taken out) imports the registries, and
    so does loading a kernel that is not ours (a program that imports us keeps numba's way)."""
    (tmp_path / "kmod.py").write_text(_FOREIGN_KERNEL)
    env = _env_without_cache(NUMBA_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}")
    registry = "numba.np.random.generator_core"  # imported by numba's refresh, by nothing else here
    run = """
        import sys
        import numpy as np
        import reconstruction, reconstruction.kernel_cache as kc
        if {numbas_own}:
            sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, kc._PatchCachingOnImport)]
        from reconstruction.linalg3 import heap_pop, heap_push
        from reconstruction.preprocess import neighbour_medians
        rng = np.random.default_rng(0)
        hd, hv, size = np.empty(8), np.empty(8, dtype=np.int64), 0
        for d in (3.0, 1.0, 2.0):
            size = heap_push(hd, hv, size, d, int(d))
        rk, nbg = rng.random(50), rng.integers(0, 50, (50, 6))
        out = np.empty(50)
        neighbour_medians(rk, nbg, np.arange(50), 5, out)
        ok = heap_pop(hd, hv, size)[:2] == (1.0, 1) and np.allclose(out, np.median(rk[nbg[:, 1:6]], axis=1))
        hits = sum(sum(k.stats.cache_hits.values()) for k in (heap_push, heap_pop, neighbour_medians))
        print(ok, hits, {registry!r} in sys.modules)
    """
    ours = run.format(numbas_own=False, registry=registry)
    assert _python(ours, env, cwd=tmp_path) == "True 0 True"  # an empty cache: compiles (and refreshes)
    assert _python(ours, env, cwd=tmp_path) == "True 3 False"
    assert _python(run.format(numbas_own=True, registry=registry), env, cwd=tmp_path) == "True 3 True"
    # A compile after light loads: numba's compiler refreshes the registries itself.
    later = ours + """
        import numba as nb
        @nb.njit
        def uses_registries(a):
            np.random.seed(0)
            return np.linalg.norm(a) + np.random.random() * 0.0
        print(uses_registries(rk) == np.linalg.norm(rk), {registry!r} in sys.modules)
    """.format(registry=registry)
    assert _python(later, env, cwd=tmp_path).splitlines() == ["True 3 False", "True True"]
    # Not our kernel: numba's own load, registries and all, with reconstruction imported.
    foreign = """
        import sys
        import numpy as np
        import reconstruction, kmod
        print(kmod.serial_sum(np.arange(10.0)), sum(kmod.serial_sum.stats.cache_hits.values()), {registry!r} in sys.modules)
    """.format(registry=registry)
    assert _python(foreign, env, cwd=tmp_path) == "45.0 0 True"  # compiled
    assert _python(foreign, env, cwd=tmp_path) == "45.0 1 True"  # loaded by numba's own method


def test_our_kernel_loads_broadcast_no_llvm_lock_events_and_numbas_callbacks_come_back(tmp_path):
    """`kernel_cache._numba_lock_events`: while one of our cached kernels loads, numba's
    "numba:llvm_lock" callbacks are off llvmlite's lock (no event reaches a listener), and they
    are back afterwards: a foreign kernel's load, and a compile, broadcast them as before. The
    loaded kernel gives the right answer."""
    (tmp_path / "kmod.py").write_text(_FOREIGN_KERNEL)
    env = _env_without_cache(NUMBA_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}")
    code = """
        import numpy as np
        import reconstruction, kmod
        from llvmlite.binding import ffi
        from numba.core import event
        from reconstruction.linalg3 import heap_push
        from reconstruction.preprocess import neighbour_medians

        class Count(event.Listener):
            n = 0
            def on_start(self, ev):
                Count.n += 1
            def on_end(self, ev):
                pass

        heap_push(np.empty(4), np.empty(4, dtype=np.int64), 0, 1.0, 1)  # the CPU target made, NRT up
        pair = list(ffi.lib._lock._cblist)
        event.register("numba:llvm_lock", Count())
        rng = np.random.default_rng(0)
        rk, nbg, out = rng.random(50), rng.integers(0, 50, (50, 6)), np.empty(50)
        neighbour_medians(rk, nbg, np.arange(50), 5, out)
        ours = Count.n
        back = ffi.lib._lock._cblist == pair and len(pair) == 1
        kmod.serial_sum(np.arange(10.0))
        hits = [sum(k.stats.cache_hits.values()) for k in (neighbour_medians, kmod.serial_sum)]
        print(hits, ours, back, Count.n - ours > 50, np.allclose(out, np.median(rk[nbg[:, 1:6]], axis=1)))
    """
    first = _python(code, env, cwd=tmp_path).split()  # an empty cache: both compile, events and all
    assert first[:2] == ["[0,", "0]"] and first[2] != "0" and first[3:] == ["True", "True", "True"], first
    assert _python(code, env, cwd=tmp_path) == "[1, 1] 0 True True True"


def test_the_light_load_keeps_numbas_method_when_numba_changes_it():
    from types import SimpleNamespace

    from reconstruction.kernel_cache import _patch_caching

    class Cache:
        def load_overload(self, sig, target_context):
            target_context.refresh()
            return self.something_else(sig, target_context)

    original = Cache.load_overload
    assert not _patch_caching(SimpleNamespace(Cache=Cache)) and Cache.load_overload is original
    import numba.core.caching

    assert _patch_caching(numba.core.caching)  # this numba: patched (on `import reconstruction`)
    assert numba.core.caching.Cache.load_overload.recon_light
