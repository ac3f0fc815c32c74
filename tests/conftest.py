"""Test-session settings.

The suite runs on pytest-xdist workers (``addopts`` in pyproject.toml). On a machine with a GPU, each worker's JAX
would otherwise preallocate most of the card's memory for itself; the workers allocate on demand instead.

Compiles are most of the suite's time, and many tests build the same program again (a planner of the same
settings, an evaluation's rollout): every process of a session (the workers, and the subprocesses tests start)
shares one JAX persistent compilation cache, in a folder made empty for the session and removed after it, so a
program is compiled once per session and loaded from there afterwards (the same executable). Nothing is kept
between sessions: a session starts cold, as on CI.

XLA compiles the suite's programs with its fast-compile settings for the CPU (:data:`FAST_COMPILE_FLAGS`,
appended to any ``XLA_FLAGS`` already set, and inherited by the subprocesses tests start): about a third of
the compile time of an MJX step, at a slower run time that the suite's tiny sizes never notice. Every check runs
unchanged; the settings change how XLA optimizes the same operations (results may differ in the last float
bits from a default build, never in what is computed).
"""

import os
import shutil
import tempfile

import pytest

#: XLA's fast-compile settings for the CPU (measured on the 2-core CPU: hopper's MJX step compiles in 5.6 s instead
#: of 15.0 s; the suite takes 6:08 instead of 12:08). Set before any test starts jax's backend, which reads
#: ``XLA_FLAGS`` once.
FAST_COMPILE_FLAGS = ("--xla_cpu_opt_preset=FAST_COMPILE", "--xla_backend_optimization_level=0",
                      "--xla_cpu_use_fusion_emitters=false")
_flags = os.environ.get("XLA_FLAGS", "").split()
os.environ["XLA_FLAGS"] = " ".join(_flags + [f for f in FAST_COMPILE_FLAGS if f not in _flags])

#: Where the session's compilation cache is (set by the first process, inherited by the workers it starts).
CACHE_ENV = "WSTS_JAX_TEST_COMPILE_CACHE"

if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def pytest_configure(config):
    if not os.environ.get(CACHE_ENV):  # the session's first process (the xdist controller, or a lone pytest)
        os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="wsts-jax-test-compile-cache-")
        config._wsts_jax_compile_cache = os.environ[CACHE_ENV]
    # JAX reads this at import; `wsts-jax` commands run by tests (cli.main) turn the cache on in the same folder.
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[CACHE_ENV]
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ[CACHE_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_unconfigure(config):
    folder = getattr(config, "_wsts_jax_compile_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
        os.environ.pop(CACHE_ENV, None)


@pytest.fixture
def fsync_log(monkeypatch):
    """A list that records, in order, ``("fsync", realpath)`` for every ``os.fsync`` (which still runs); a test
    appends its own events beside them to check what reached the disk before what."""
    events = []
    real_fsync = os.fsync

    def fsync(fd):
        events.append(("fsync", os.path.realpath(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return events
