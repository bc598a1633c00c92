"""JAX's persistent compilation cache for the ``octojax`` command.

Most of a first run is XLA compiling the kernels (the demo: ~25 s compiling, ~3 s running);
with the cache, later runs of the same sizes load them from disk. Location: the environment
variable ``OCTOJAX_JAX_CACHE`` when set (``off`` disables the cache), else
``$XDG_CACHE_HOME/octojax/jax`` (``~/.cache/octojax/jax``). Only compilations longer than
``min_compile_s`` are stored.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import jax

log = logging.getLogger(__name__)


def compilation_cache_dir() -> Path | None:
    """Where the cache lives (see the module docstring); None when disabled."""
    env = os.environ.get("OCTOJAX_JAX_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "octojax" / "jax"


def enable_compilation_cache(path: str | Path | None = None, min_compile_s: float = 0.5
                             ) -> Path | None:
    """Point JAX's persistent compilation cache at ``path`` (default
    :func:`compilation_cache_dir`); returns the folder, or None when disabled or the folder
    cannot be made (then JAX compiles as usual)."""
    folder = Path(path) if path is not None else compilation_cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        log.warning("JAX compilation cache disabled: cannot create %s (%s)", folder, err)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    return folder
