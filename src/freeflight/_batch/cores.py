"""CPU cores for `fit_batch`: cores as JAX devices (blocks of a chunk side by side),
and one BLAS thread while it runs (so that no core is lost to spinning threads)."""

from __future__ import annotations

import functools
import os

import jax
from threadpoolctl import threadpool_limits

from .._errors import FreeflightError


def use_cpu_cores(count: int | None = None) -> int:
    """Make `count` CPU cores JAX devices (default: every core this process may use).

    XLA runs a compiled call on one core; `fit_batch` splits each chunk over
    ``jax.devices()`` and runs the blocks side by side, one thread per device, so
    with every core a device it uses every core (measured on the 2-core benchmark
    machine: 1.4-1.5x the fits per second of one device; B3 in
    benchmarks/README.md). It is JAX's ``jax_num_cpu_devices`` setting (the same as
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N``):
    it must be made before JAX's first computation in the process, so call it
    right after ``import freeflight``. It does not change single fits, which run
    on the first device.

    **Returns:** the number of CPU devices set. Raises `FreeflightError` if JAX has
    already started with another count.
    """
    if count is None:
        count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    count = int(count)
    if count < 1:
        raise FreeflightError(f"use_cpu_cores needs a positive count of cores, not {count}")
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        started = len(jax.devices("cpu"))
        if started != count:
            raise FreeflightError(
                f"use_cpu_cores({count}) came too late: JAX already runs with {started} CPU device(s); "
                "call it right after import freeflight, before any computation") from None
    return count


def one_blas_thread(function):
    """Run `function` with one BLAS/LAPACK thread (`threadpoolctl`).

    The LAPACK calls of `fit_batch` are small (one 24 x 6 SVD per flight and step
    inside the compiled solve, which jaxlib hands to SciPy's OpenBLAS; QR solves of
    the starting values in NumPy), too small to gain from threads, yet OpenBLAS
    keeps its idle threads spinning: on the 2-core benchmark machine one process
    kept both cores busy (1.77 cores of CPU time) for the work of one, and two
    devices gained 1.1x. With one thread: 1.0 cores, and two devices 1.4-1.5x.
    """
    @functools.wraps(function)
    def wrapped(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return function(*args, **kwargs)

    return wrapped
