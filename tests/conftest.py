"""One compilation cache for the whole test run.

Most of the suite's time is XLA compiling the same few programs (the Gemini fit, the
batch, the diagnosis refits) in every process that needs them: the two pytest-xdist
workers, the `freeflight` command run by the CLI tests, the notebook kernels. The
run's first process to compile a program stores it in one folder
(``$FREEFLIGHT_CACHE``, made here for the run before freeflight is imported, removed
at its end); the others load it. ``import freeflight`` turns the cache on in that
folder, as it does for a user in ``~/.cache/freeflight/jax`` (`freeflight._cache`).

The programs are compiled by XLA's cheapest CPU compiler settings (`TEST_XLA_FLAGS`).

Each file's programs are released at its end (`freeflight.release_programs`): a
pytest-xdist worker runs half the suite and meets more distinct programs than a
user's session, and JAX's in-memory caches (of `simulate`, `jacobian`) are bounded
by nothing but that. The next file loads what it needs from the run's folder.

The files reach the workers in pytest-xdist's order (since 3.8: most tests first).
Handing them out longest first instead (``--no-loadscope-reorder``, an ordered list
here until 2026-12-24, which that reordering had silently overridden) was slower:
10:06 against 9:11 back to back, with 18.9 against 16.7 minutes of CPU (files that
need the same programs ran side by side, both compiling them, is the likely cause).

Where the time goes (2026-12-25, JAX's compile events counted in the two workers):
of ~1,090 worker-seconds, XLA compiled 904 programs in 307 s, tracing took 252 s and
lowering 47 s; the rest is running them, Python, and subprocesses. JAX's cache hit 40
times: the programs are nearly all distinct. The corrections' ``window`` programs (92)
take ~60% of all trace and compile time, 2.3-2.8 s of each for the four Gemini
flights; two thirds of the equations traced for one are made by JAX's jvp and vmap
rules of the integration's while loops. Compiling the solves at -O2 (they ran 2-4x
faster) made the suite slower: 12:07 against 9:44; so did -O1 for every program,
12:44 against 11:29 back to back (23.5 against 20.7 minutes of CPU).

Why those programs are distinct (a log of every program the suite prepared, same
day): 142 ``window`` programs were prepared, 90 of them distinct, 52 loaded from the
run's folder. They differ by model (the catalog's seven, the tests' own, each
diagnosis's extended variants), flights, stations and free unknowns; padding every
fit's unknowns and fixed values to buckets, as the diagnosis does, would merge only
4 to 8 of them.
Integrating the sensitivities as states instead of `jacfwd` through the solver (the
paper's Eq. 5 as one augmented ODE; a separate experiment, four Gemini flights)
traced in 0.9 s against 1.5 s and compiled alike: ~50 s of the suite's ~1,060
worker-seconds. Neither brings the suite near five minutes on two cores.
"""

from __future__ import annotations

import os
import shutil
import tempfile

_OWN = "FREEFLIGHT_TEST_CACHE_OWNER"

#: XLA's CPU compiler at its cheapest for the suite (in ``XLA_FLAGS``, which the
#: pytest-xdist workers, the CLI tests' processes and the notebook kernels inherit;
#: ``FREEFLIGHT_TEST_XLA=default`` leaves XLA's defaults). The suite compiles ~1,800
#: programs and runs most of them a few times, so compiling is most of its time:
#: LLVM unoptimised (-O0), and XLA's classic fusion emitters for every program (as
#: freeflight's own programs use anyway: `freeflight._cpu.compile_program`). Measured
#: on the 2-core machine, back to back on 2026-12-24: the suite took 9:29 against
#: 11:15 with the classic emitters at LLVM's default -O2 (16.9 against 20.5 minutes
#: of CPU), and 17:39 on the tree before, with XLA's defaults throughout, an hour
#: earlier. The programs compute the same to rounding, far inside the tests'
#: tolerances; they run up to 2x slower, which the benchmarks (at -O2, as users run)
#: measure, not the tests.
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")

if os.environ.get("FREEFLIGHT_TEST_XLA") != "default":  # before JAX starts; a no-op in the workers
    _given = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join([_given] + [f for f in TEST_XLA_FLAGS if f.split("=")[0] not in _given]).strip()

if "PYTEST_XDIST_WORKER" not in os.environ and not os.environ.get("FREEFLIGHT_CACHE"):
    os.environ["FREEFLIGHT_CACHE"] = tempfile.mkdtemp(prefix="freeflight-test-cache-")
    os.environ[_OWN] = str(os.getpid())  # the workers inherit both

import freeflight  # noqa: E402  (turns the cache on in that folder)
import pytest  # noqa: E402


@pytest.hookimpl(trylast=True)  # after pytest has torn down the file's fixtures
def pytest_runtest_teardown(item, nextitem):
    if nextitem is None or nextitem.path != item.path:  # the last test of its file
        freeflight.release_programs()


def pytest_unconfigure(config):
    if os.environ.get(_OWN) == str(os.getpid()):
        shutil.rmtree(os.environ["FREEFLIGHT_CACHE"], ignore_errors=True)
