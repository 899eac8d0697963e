"""Test configuration: float64 everywhere (the project's rule for tests), and one JAX
persistent compilation cache per test session (a temporary directory, removed at exit;
``JAXSPARK_TEST_COMPILE_CACHE=0`` switches it off). Many tests compile the same program through
fresh ``jax.jit`` objects (a new ``make_step`` per scene, the CLI in subprocesses, which inherit
the directory): the cache, keyed by the program itself, compiles each once per session."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
if os.environ.get("JAXSPARK_TEST_COMPILE_CACHE", "1") != "0" and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxspark-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
