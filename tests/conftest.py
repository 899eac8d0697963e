"""Test configuration: float64 everywhere (the project's rule for tests).

``JAXSPARK_TEST_CPU_LOG=path``: append one JSON line per test with its CPU seconds (this process
plus the child processes it waited for: notebook kernels, CLI subprocesses) and its wall
seconds, setup + call + teardown; CPU time does not depend on what else the machine runs, so
it is what scripts/suite_cpu.py sums per file (docs/benchmarks/suite.json).

One JAX persistent compilation cache for the session: a fresh temporary directory, made by the
first pytest process (the xdist controller) and handed through the environment to the workers
and to every child process (CLI subprocesses, the notebook kernel), removed at its exit. A
program compiled by one of them (a scene's set-up, a step) is then loaded by the others instead
of compiled again; nothing outlives the session. ``JAXSPARK_TEST_JAX_CACHE=0``: no cache (every
process compiles for itself); an already set ``JAX_COMPILATION_CACHE_DIR`` is used as it is.
"""

import atexit
import json
import os
import resource
import shutil
import tempfile
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def _session_compilation_cache():
    if os.environ.get("JAXSPARK_TEST_JAX_CACHE", "1") == "0":
        return
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        path = tempfile.mkdtemp(prefix="jaxspark-test-jax-cache-")
        owner = os.getpid()
        atexit.register(lambda: os.getpid() == owner and shutil.rmtree(path, ignore_errors=True))
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")


_session_compilation_cache()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
# before any computation creates the CPU client: the host neighbour searches inside compiled
# chunks need synchronous dispatch (jaxspark._dispatch)
jax.config.update("jax_cpu_enable_async_dispatch", False)
if os.environ.get("JAX_COMPILATION_CACHE_DIR") and os.environ.get("JAXSPARK_TEST_JAX_CACHE", "1") != "0":
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

_CPU_LOG = os.environ.get("JAXSPARK_TEST_CPU_LOG")

#: the files that cost most (CPU seconds, docs/benchmarks/suite.json), most expensive first.
#: They are collected first, and with ``--dist loadfile --no-loadscope-reorder`` the xdist
#: workers take files in collection order: the long files start at once and the short ones
#: fill the end (longest-first scheduling), instead of a long file starting last on one worker.
HEAVY_FIRST = ("test_notebooks.py", "test_leader_tip.py", "test_field_direct.py",
               "test_products.py", "test_field_mesh.py", "test_tree.py", "test_step_validation.py",
               "test_stability.py", "test_step.py", "test_plot.py", "test_readme.py",
               "test_planar_front.py", "test_cli.py", "test_sph_engine.py", "test_axis_ring.py",
               "test_streamer_benchmark.py", "test_scan.py")


def pytest_collection_modifyitems(session, config, items):
    """Heavy files first (HEAVY_FIRST order), every file's tests in their own order."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    first = len(rank)
    items[:] = sorted(items, key=lambda it: rank.get(it.path.name, first))


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


if _CPU_LOG:
    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        c0, t0 = _cpu_s(), time.perf_counter()
        yield
        rec = {"test": item.nodeid, "cpu_s": round(_cpu_s() - c0, 3),
               "wall_s": round(time.perf_counter() - t0, 3), "pid": os.getpid(),
               "load": round(os.getloadavg()[0], 2)}
        with open(_CPU_LOG, "a") as f:
            f.write(json.dumps(rec) + "\n")
