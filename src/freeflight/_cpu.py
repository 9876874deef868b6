"""How freeflight uses the CPU: cores as JAX devices (`fit_batch` spreads its queues
over them), one BLAS thread while a fit, a batch or a diagnosis runs, XLA's CPU
scheduler kept from spreading small operations over threads, its programs compiled
by XLA's classic fusion emitters (`compile_program`), and SciPy's LAPACK handed to
jaxlib without importing `scipy.linalg` (`lapack_ready`).

The programs of the differential corrections are loops of many small operations
(an integration step of a few flights is microseconds of arithmetic). XLA's CPU
"concurrency optimized scheduler" runs independent operations of such a loop on
several threads, which then wait for one another at every step: measured on the four
Gemini flights (2-core machine, one core busy with other work), a compiled fit took
18.5 ms and 1.8 cores with it, 10.6 ms and 1.05 cores without; batches were no
faster with it. It is an XLA flag read when JAX starts its CPU backend (a
per-program ``compiler_options`` entry did not take effect), so `quiet_scheduler`
sets it in ``XLA_FLAGS`` at ``import freeflight`` unless the flag is given there
already or ``FREEFLIGHT_XLA_SCHEDULER=keep`` is set. It changes nothing once JAX has
computed something in the process.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import pathlib
import sys
import threading

import jax
from threadpoolctl import ThreadpoolController

from ._errors import FreeflightError

#: The XLA flag `quiet_scheduler` sets.
SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def quiet_scheduler() -> bool:
    """Add ``SCHEDULER_FLAG=false`` to ``XLA_FLAGS`` (see the module docstring);
    True when it was added."""
    flags = os.environ.get("XLA_FLAGS", "")
    if SCHEDULER_FLAG in flags or os.environ.get("FREEFLIGHT_XLA_SCHEDULER", "") == "keep":
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {SCHEDULER_FLAG}=false".strip()
    return True


#: XLA's compile options for freeflight's programs on the CPU (`compile_program`).
CPU_COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_options_known = True  # False once this XLA has said it has no such option


def compile_options(platform: str) -> dict:
    """The compile options of freeflight's programs on `platform`: `CPU_COMPILE_OPTIONS`
    on the CPU; none on other platforms, with ``FREEFLIGHT_XLA_EMITTERS=keep`` (XLA's
    defaults), or once this XLA has refused them. A stored program's identity names
    them (`freeflight._compiled.environment`)."""
    if platform != "cpu" or not _options_known or os.environ.get("FREEFLIGHT_XLA_EMITTERS", "") == "keep":
        return {}
    return CPU_COMPILE_OPTIONS


def compile_program(lowered, platform: str):
    """``lowered.compile()``, on the CPU with `CPU_COMPILE_OPTIONS`.

    XLA's newer (MLIR) fusion emitters, its CPU default since 2025, take ~1.5x the
    time of its classic emitters to compile the differential corrections' programs
    (hundreds of small fusions in a loop), and the programs run no faster. Measured
    on the 2-core benchmark machine, three alternating fresh processes each
    (``FREEFLIGHT_XLA_EMITTERS=keep`` for the default): the four Gemini flights'
    first fit compiled in 2.1-2.2 s against 3.3-3.4 s and took 4.0-4.1 s against
    5.2-5.4 s; a warm fit took 30-31 ms either way; `fit_batch` of 2,000
    heterogeneous B3 flights warmed up in 8.4-8.7 s against 10.9-11.0 s and fitted
    432-459 flights/s against 442-448, to the same solutions. A per-program option
    (not ``XLA_FLAGS``), so that the user's own JAX programs compile as JAX compiles
    them, and an XLA that no longer knows the option compiles with its defaults
    instead of failing.
    """
    global _options_known
    options = compile_options(platform)
    if not options:
        return lowered.compile()
    try:
        return lowered.compile(compiler_options=options)
    except Exception as error:  # jaxlib's JaxRuntimeError: "No such compile option"
        if "compile option" not in str(error):
            raise
        _options_known = False
        return lowered.compile()


def use_cpu_cores(count: int | None = None) -> int:
    """Make `count` CPU cores JAX devices (default: every core this process may use).

    XLA runs a compiled call on one core; `fit_batch` splits the flights over
    ``jax.devices()`` and runs one queue per device, each from its own thread, so
    with every core a device it uses every core (measured on the 2-core benchmark
    machine: 1.45-1.65x the fits per second of one device; B3 in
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


def one_blas_thread():
    """A context in which BLAS and LAPACK run on one thread (`threadpoolctl`): `fit`,
    `fit_batch` and `diagnose` do their work in it (inside their own bodies, so
    that their warnings still point at the caller's line).

    Their LAPACK calls are small (a 96 x 12 SVD per step inside the compiled solve,
    which jaxlib hands to SciPy's OpenBLAS; the statistics' SVDs and Cholesky
    factors, the residual model's L-BFGS-B in NumPy and SciPy), too small to gain
    from threads, yet OpenBLAS keeps its idle threads spinning. Measured on the
    2-core benchmark machine: in `fit_batch` one process kept both cores busy (1.77
    cores of CPU time) for the work of one, and two devices gained 1.1x; with one
    thread: 1.0 cores, and two devices 1.4-1.5x. A warm `fit` of the four Gemini
    flights took 38 ms against 44 ms (one flight: 28 against 35 ms), their
    `diagnose` 0.20 s against 0.22 s (medians of 21, alternating in one process);
    with the other core busy, the residual model's L-BFGS-B spent 0.2 s in
    OpenBLAS's threads where it needs 1 ms.
    """
    return _blas().limit(limits=1, user_api="blas")


@functools.lru_cache(maxsize=1)
def _blas():
    """The BLAS libraries' thread pools, found once (``threadpool_limits`` looks for
    them at every call, ~1.3 ms): SciPy's, which jaxlib's LAPACK calls use, loaded
    first."""
    if not lapack_ready():  # loads SciPy's OpenBLAS, as every fit's solve does
        importlib.import_module("scipy.linalg")  # a JAX without that step: SciPy's OpenBLAS all the same

    return ThreadpoolController()


#: SciPy's BLAS and LAPACK for Cython, whose functions jaxlib's CPU LAPACK kernels call.
SCIPY_LAPACK = ("scipy.linalg.cython_blas", "scipy.linalg.cython_lapack")


def can_load_programs() -> bool:
    """Whether this JAX can run a compiled program loaded from disk that calls LAPACK:
    whether it has the step that hands LAPACK to one (``initialize_lapack``, since
    jax 0.10). Where it has not, `freeflight._compiled` loads no stored program and
    traces and compiles instead."""
    from jax._src.lax import linalg

    return hasattr(linalg, "initialize_lapack")


@functools.lru_cache(maxsize=1)
def lapack_ready() -> bool:
    """Hand SciPy's LAPACK to jaxlib, as JAX does before it runs a program with LAPACK
    calls (a compiled program loaded from disk does not: `freeflight._compiled`);
    False where this JAX has no such step.

    jaxlib imports `SCIPY_LAPACK` by name, which runs `scipy.linalg`'s ``__init__``
    and with it all of `scipy.linalg`: 0.1-0.2 s on the 2-core machine, a tenth to a
    sixth of a warm ``freeflight fit`` (issue #21), where the two extension modules
    alone load in ~0.01 s. So, unless `scipy.linalg` is imported already, they are
    loaded here from SciPy's folder under their own names, for jaxlib to find, and
    taken out of ``sys.modules`` again once it has their functions: a later
    ``import scipy.linalg`` loads them as usual (the same modules: Cython's are one
    per process). Where that fails (another layout of SciPy), the plain import."""
    if not can_load_programs():
        return False
    from jax._src.lax import linalg

    with _PLACING:
        placed = [] if "scipy.linalg" in sys.modules else _place(SCIPY_LAPACK)
        try:
            linalg.initialize_lapack()
        finally:
            for name in placed:
                del sys.modules[name]
    return True


_PLACING = threading.Lock()


def _place(names) -> list[str]:
    """Load the extension modules `names` of one SciPy package without importing the
    package, into ``sys.modules``; the names placed (none where any fails)."""
    placed = []
    try:
        spec = importlib.util.find_spec("scipy")
        folder = pathlib.Path(spec.origin).parent.joinpath(*names[0].split(".")[1:-1])
        for name in names:
            if name in sys.modules:
                continue
            path = next(folder.glob(f"{name.rpartition('.')[2]}.*.so"))
            found = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(found)
            sys.modules[name] = module
            placed.append(name)
            found.loader.exec_module(module)
    except Exception:  # noqa: BLE001  (no SciPy of this layout: jaxlib imports it itself)
        for name in placed:
            del sys.modules[name]
        return []
    return placed
