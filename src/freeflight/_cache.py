"""JAX's persistent compilation cache for freeflight's programs: on from ``import
freeflight`` (``$FREEFLIGHT_CACHE``, default ``~/.cache/freeflight/jax``;
``FREEFLIGHT_CACHE=off`` turns it off), so a second process loads instead of
compiling.

JAX never stores a program that contains host callbacks, and equinox's runtime checks
(inside diffrax) are host callbacks unless equinox's ``EQX_ON_ERROR`` is ``nan``. Every
compiled function of freeflight is therefore wrapped by `quiet_checks` (`quiet_jit`): while it
traces, the checks yield NaN, which freeflight treats as a failed integration. The
setting is restored after each call, so a user's own equinox programs keep equinox's
default. An ``EQX_ON_ERROR`` set in the environment (``breakpoint`` to debug) wins.
"""

from __future__ import annotations

import contextlib
import functools
import os
import pathlib

import jax

#: Values of ``$FREEFLIGHT_CACHE`` that turn the cache off.
OFF = ("off", "0", "no", "false")

_FOLDER: list[pathlib.Path] = []  # the folder in use, once enabled


def enable_compilation_cache(path: str | os.PathLike | None = None, *, cacheable_checks: bool = False) -> pathlib.Path:
    """Keep compiled programs on disk so that a second process skips compilation.
    ``import freeflight`` calls it with the default folder (unless
    ``FREEFLIGHT_CACHE=off``); call it to use another folder (one shared by a
    cluster's nodes).

    **Arguments:**

    - `path`: the cache folder; default ``$FREEFLIGHT_CACHE`` or
      ``~/.cache/freeflight/jax``. Created if missing.
    - `cacheable_checks`: freeflight's own programs are cacheable whatever this
      says (`quiet_checks`); True also makes equinox's checks yield NaN in every
      program the process traces from now on (``EQX_ON_ERROR=nan``), so that a
      user's own equinox programs can be cached too.

    **Returns:** the folder used. Every compilation taking 0.1 s or more is stored,
    whatever its size (JAX's default keeps only those over 1 s); nothing is evicted
    (remove the folder to clear it). Only XLA's compilation is saved: tracing the
    program in Python is repeated by every process. Programs with other host callbacks (the iteration
    log of `fit` with ``on_iteration``) still compile in every process.
    """
    from jax.experimental.compilation_cache import compilation_cache

    folder = pathlib.Path(path or os.environ.get("FREEFLIGHT_CACHE") or "~/.cache/freeflight/jax").expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    compilation_cache.reset_cache()  # a compile before this call would have fixed "no cache"
    _FOLDER[:] = [folder]
    errors = _equinox_errors() if cacheable_checks else None
    if errors is not None:
        errors.EQX_ON_ERROR = "nan"
    return folder


def enable_default() -> pathlib.Path | None:
    """The cache as ``import freeflight`` turns it on: None where
    ``FREEFLIGHT_CACHE`` is off, the folder cannot be written (an unwritable home:
    run uncached), or JAX is older than 0.10 (`freeflight._cpu.can_load_programs`).
    The XLA of those logs a false error at every load of a cached CPU program
    ("Target machine feature +prefer-no-scatter is not supported on the host machine
    ... SIGILL", seen on jax 0.8.3 on the machine that compiled it), and freeflight's
    own stored programs do not load there at all; `enable_compilation_cache` still
    turns it on when asked."""
    from ._cpu import can_load_programs

    if os.environ.get("FREEFLIGHT_CACHE", "").lower() in OFF or not can_load_programs():
        return None
    try:
        return enable_compilation_cache()
    except OSError:
        return None


def folder() -> pathlib.Path | None:
    """The cache folder in use, None while the cache is off."""
    return _FOLDER[0] if _FOLDER else None


def _equinox_errors():
    """equinox's module whose ``EQX_ON_ERROR`` its checks read at trace time; None
    where the user set ``EQX_ON_ERROR`` in the environment (theirs wins) or this
    equinox keeps it elsewhere."""
    from equinox import _errors

    return None if "EQX_ON_ERROR" in os.environ or not hasattr(_errors, "EQX_ON_ERROR") else _errors


@contextlib.contextmanager
def checks_as_nan():
    """While the block runs, equinox's checks trace as NaN (no host callback)."""
    errors = _equinox_errors()
    if errors is None:
        yield
        return
    before = errors.EQX_ON_ERROR
    errors.EQX_ON_ERROR = "nan"
    try:
        yield
    finally:
        errors.EQX_ON_ERROR = before


def quiet_checks(function):
    """`function` (a compiled function of freeflight) with equinox's runtime checks
    yielding NaN while it runs, so that what it traces has no host callback and can
    be cached; equinox's setting restored after the call."""

    @functools.wraps(function)
    def quietly(*args, **kwargs):
        with checks_as_nan():
            return function(*args, **kwargs)

    return quietly


def quiet_jit(function):
    """``eqx.filter_jit(function)`` with equinox's checks quiet while it runs
    (`quiet_checks`): freeflight's compiled functions outside the corrections
    (`simulate`, `jacobian`, a problem's residuals). equinox is imported at the
    first call, not where the function is defined, so that a process that calls
    none of them (a warm ``freeflight fit``: issue #21) never imports it."""

    @functools.cache
    def compiled():
        import equinox as eqx

        return eqx.filter_jit(function)

    @functools.wraps(function)
    def call(*args, **kwargs):
        return compiled()(*args, **kwargs)

    return quiet_checks(call)
