"""CPU dispatch setting the host callbacks need: synchronous dispatch on the CPU backend.

The neighbour lists and the near-field pairs are built on the host inside the compiled step
(``jax.pure_callback`` around scipy's cKDTree: jaxspark.neighbors, jaxspark.field.near). With
the CPU client's asynchronous dispatch (JAX's default) a compiled chunk of steps that calls them
inside ``lax.scan`` can stop for good, every thread waiting (measured: the streamer benchmark at
17 685 particles, never past its first chunk; the same chunk runs with synchronous dispatch;
JAX issues 25861 and 24255 describe this class of hang). The flag is read when the CPU client
is created, so :func:`synchronous_cpu_dispatch` sets it at import of the modules that add the
callbacks, and warns once if a CPU client already exists with asynchronous dispatch (then set
``jax.config.update("jax_cpu_enable_async_dispatch", False)`` before the first JAX computation,
or ``JAX_CPU_ENABLE_ASYNC_DISPATCH=false`` in the environment).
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
