"""CPU dispatch setting for the host callbacks: synchronous dispatch on the CPU backend.

The neighbour lists and the near-field pairs are built on the host inside the compiled step
(``jax.pure_callback`` around scipy's cKDTree: jaxspark.neighbors, jaxspark.field.near). A
compiled chunk of steps that calls them inside ``lax.scan`` can stop for good, every thread
waiting in XLA (the main thread in ``Execute``, waiting on an async value nobody completes).
Measured on the streamer benchmark (2 CPU cores, jax 0.10.2): with 20-step chunks (four
observation blocks) at 17 685 particles, asynchronous dispatch (JAX's default) hung in the
first chunk (2 of 2 runs) and synchronous dispatch in the second (1 of 1); with
``--xla_cpu_multi_thread_eigen=false`` as well, in the first (2 of 2, also at 35 925
particles); 5-step chunks (one block) with synchronous dispatch ran on. Up to ~9 400 particles
20-step chunks never hung (800-step runs). The cause is not found; JAX issues 25861 (async
dispatch with callbacks in loops) and 24255 (callbacks whose inputs pass through
``device_put``, as pure_callback's do) describe this class of hang. :func:`synchronous_cpu_dispatch`
asks for synchronous dispatch (read when the CPU client is created) at import of the modules
that make arrays or add the callbacks, and warns once if a CPU client already exists with
asynchronous dispatch (then set ``jax.config.update("jax_cpu_enable_async_dispatch", False)``
before the first JAX computation).
"""

from __future__ import annotations

import warnings

__all__ = ["synchronous_cpu_dispatch"]

_WARNED = False


def _cpu_client_exists() -> bool:
    try:
        from jax._src import xla_bridge

        return "cpu" in getattr(xla_bridge, "_backends", {})
    except Exception:  # a private detail of JAX: without it, assume none exists yet
        return False


def synchronous_cpu_dispatch() -> bool:
    """Ask for synchronous CPU dispatch; True if it is (or will be) in effect."""
    global _WARNED
    import jax

    if not jax.config.read("jax_cpu_enable_async_dispatch"):
        return True
    if not _cpu_client_exists():
        jax.config.update("jax_cpu_enable_async_dispatch", False)
        return True
    if not _WARNED:
        _WARNED = True
        warnings.warn("jaxspark: JAX's CPU client was created with asynchronous dispatch, under "
                      "which compiled chunks with host neighbour searches can hang; set "
                      "jax.config.update('jax_cpu_enable_async_dispatch', False) before the first "
                      "JAX computation (see jaxspark._dispatch)", RuntimeWarning, stacklevel=3)
    return False
