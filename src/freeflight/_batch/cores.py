"""CPU cores as JAX devices, so that `fit_batch` fits blocks of a chunk side by side."""

from __future__ import annotations

import os

import jax

from .._errors import FreeflightError


def use_cpu_cores(count: int | None = None) -> int:
    """Make `count` CPU cores JAX devices (default: every core this process may use).

    XLA runs a compiled call on one core; `fit_batch` splits each chunk over
    ``jax.devices()`` and runs the blocks side by side, one thread per device, so
    with every core a device it uses every core (measured on a 2-core machine: 1.7x
    the fits per second of one device). It is JAX's ``jax_num_cpu_devices``
    setting (the same as ``XLA_FLAGS=--xla_force_host_platform_device_count=N``):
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
