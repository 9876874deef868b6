"""Persistent compilation cache: a second process skips XLA's compilation of the
batch programs (and of every other compiled program of freeflight)."""

from __future__ import annotations

import os
import pathlib

import jax


def enable_compilation_cache(path: str | os.PathLike | None = None, *, cacheable_checks: bool = True) -> pathlib.Path:
    """Keep compiled programs on disk so that a second process skips compilation.

    **Arguments:**

    - `path`: the cache folder; default ``$FREEFLIGHT_CACHE`` or
      ``~/.cache/freeflight/jax``. Created if missing.
    - `cacheable_checks`: JAX never stores a program containing host callbacks,
      and equinox's runtime checks (inside diffrax) are host callbacks unless
      ``EQX_ON_ERROR=nan``; True sets that for programs traced from now on (a
      failed check then yields NaN, which freeflight treats as a failed
      integration). Programs with other callbacks (the iteration log of `fit`)
      still compile in every process.

    **Returns:** the folder used. Every compilation taking 0.1 s or more is stored,
    whatever its size (JAX's default keeps only those over 1 s). Only XLA's
    compilation is saved: tracing the program in Python is repeated by every
    process. Call it before the first fit of the process.
    """
    from jax.experimental.compilation_cache import compilation_cache

    folder = pathlib.Path(path or os.environ.get("FREEFLIGHT_CACHE") or "~/.cache/freeflight/jax").expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    compilation_cache.reset_cache()  # a compile before this call would have fixed "no cache"
    if cacheable_checks:
        from equinox import _errors

        if hasattr(_errors, "EQX_ON_ERROR"):  # read by equinox at trace time
            _errors.EQX_ON_ERROR = "nan"
    return folder
