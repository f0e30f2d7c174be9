"""JAX's persistent compilation cache for the learned core.

The H-step value and gradient compiles to a few hundred XLA kernels, once per shape (policy structure,
horizon, preview length, padded GP size), and a learning run meets a few shapes. With the cache on, XLA's
executables are written to disk, and a later run (the next ``gptrack-ctrl compare``, another fit in a sweep,
the next test session) loads them instead of compiling. The cache is keyed by the compiled program, the JAX
version and the compiler flags, so a stale entry is never used.

The package never changes JAX's configuration on import: the command line, the experiment scripts and the
test suite call :func:`enable_compilation_cache`; library users may call it too.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

#: environment variable that overrides the default cache folder
ENV_VAR = "GPTRACK_CTRL_CACHE"


def default_cache_dir() -> Path:
    """``$GPTRACK_CTRL_CACHE``, else ``$XDG_CACHE_HOME/gptrack_ctrl/jax``, else ``~/.cache/gptrack_ctrl/jax``."""
    if os.environ.get(ENV_VAR):
        return Path(os.environ[ENV_VAR])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "gptrack_ctrl" / "jax"


def enable_compilation_cache(path: str | Path | None = None, *, min_compile_seconds: float = 0.5) -> Path:
    """Turn on JAX's persistent compilation cache for this process.

    Parameters
    ----------
    path : str or Path, optional
        Cache folder (created if missing); :func:`default_cache_dir` when omitted.
    min_compile_seconds : float
        Only programs that took at least this long to compile are stored.

    Returns
    -------
    Path
        The cache folder in use.
    """
    if not min_compile_seconds >= 0:
        raise ValueError(f"min_compile_seconds must be non-negative, got {min_compile_seconds}")
    folder = Path(path) if path is not None else default_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
