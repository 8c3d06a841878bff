"""Shared pytest set-up: compiled kernels before the first test, deterministic hypothesis.

Kernels: a test must never pass or fail by whether numba compiled before it (a service
job that compiles on a cold cache takes minutes and outlives any wait). The set-up
(`scripts/bootstrap.sh`) runs the warm-up; if the suite is started without it (a bare
``pytest`` on a cold cache), the session start runs it, once, before any test. At the
end the summary names every kernel signature compiled during the tests, in this process
or in a worker or server it started (new or rewritten cache index files): each one is a
path the warm-up (`reconstruction.warmup.TASKS`) does not take yet.

Hypothesis: deterministic unless HYPOTHESIS_PROFILE=dev. The random profile once drew a
CSG case with no crossing ray (seed 117836) and failed a precondition, not a property:
the suite a CI runs must not depend on the draw.
"""
import os
import sys

from hypothesis import HealthCheck, settings

settings.register_profile("ci", max_examples=30, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=30, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

def _cache_indexes():
    """{index file: (mtime_ns, size)} of numba's cache folder."""
    from reconstruction.kernel_cache import cache_dir

    out = {}
    for p in cache_dir().rglob("*.nbi"):
        try:
            st = p.stat()
        except OSError:
            continue
        out[str(p)] = (st.st_mtime_ns, st.st_size)
    return out


def pytest_sessionstart(session):
    from reconstruction import warmup

    if not warmup.is_warm():
        # The terminal reporter writes past pytest's capture (a print here would be swallowed).
        tr = session.config.pluginmanager.get_plugin("terminalreporter")
        say = tr.write_line if tr is not None else (lambda s: print(s, file=sys.stderr, flush=True))
        say("conftest: the numba kernels are not compiled for this code; compiling them once before "
            "the tests (`recon warmup`: about 2-3 minutes on 2 cores when cold, seconds after a small edit)")
        warmup.warm_up(log=say)
    session.config._recon_numba_indexes = _cache_indexes()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    before = getattr(config, "_recon_numba_indexes", None)
    if before is None:
        return
    after = _cache_indexes()
    changed = sorted(os.path.basename(p) for p, st in after.items() if before.get(p) != st)
    if changed:
        terminalreporter.write_line(
            f"numba: {len(changed)} kernel cache indexes written during the tests (signatures the "
            f"warm-up does not compile): {', '.join(changed)}", yellow=True)
    else:
        terminalreporter.write_line("numba: no kernel compiled during the tests (the warm-up covered them all)")
