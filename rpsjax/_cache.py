"""JAX's persistent compilation cache, for processes that solve the same shapes again.

A fresh process compiles every solver it calls (seconds each on a CPU); with the cache on,
a later process with the same shapes loads the compiled programs instead. Importing rpsjax
never turns it on: the ``rpsjax`` command does (``--no-cache`` or ``RPSJAX_NO_CACHE=1`` to
stop it), a library user calls :func:`enable_compilation_cache`.
"""

from __future__ import annotations

import os

import jax


def default_cache_dir() -> str:
    """``$RPSJAX_CACHE_DIR``, else ``rpsjax/xla`` under ``$XDG_CACHE_HOME`` (default ``~/.cache``)."""
    if os.environ.get("RPSJAX_CACHE_DIR"):
        return os.environ["RPSJAX_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "rpsjax", "xla")


def enable_compilation_cache(path: str | None = None, min_compile_seconds: float = 0.0) -> str | None:
    """Turn on JAX's persistent compilation cache in ``path`` (default :func:`default_cache_dir`).

    Programs that took at least ``min_compile_seconds`` to compile are stored, and rpsjax's larger
    programs are also kept traced (``rpsjax-programs/`` in the folder: a later process with the
    same shapes skips tracing them). Call it before the first solve. A cache folder already
    configured for JAX (``JAX_COMPILATION_CACHE_DIR``) is kept. Returns the folder in use, or None
    when it cannot be created (then nothing changes).
    """
    current = getattr(jax.config, "jax_compilation_cache_dir")  # (a flag the type stubs do not name)
    if current and path is None:
        return current
    path = path or default_cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_seconds)
    return path


def cache_disabled_by_environment() -> bool:
    """``RPSJAX_NO_CACHE`` set to anything but empty or ``0``."""
    return os.environ.get("RPSJAX_NO_CACHE", "") not in ("", "0")
