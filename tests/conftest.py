"""One compilation cache for the whole test run.

Most of the suite's time is XLA compiling the same few programs (the Gemini fit, the
batch, the diagnosis refits) in every process that needs them: the two pytest-xdist
workers, the `freeflight` command run by the CLI tests, the notebook kernels. The
run's first process to compile a program stores it in one folder
(``$FREEFLIGHT_CACHE``, made here for the run, removed at its end); the others load
it. The same as a user's `ff.enable_compilation_cache()` (on in the command).

That call also makes equinox's runtime checks yield NaN instead of raising
(``EQX_ON_ERROR=nan``: JAX never caches a program with host callbacks), so the suite
runs freeflight as the command does. Python's default (checks raise) is still run by
the subprocesses that do not enable the cache (the two-device test), and the whole
suite passed in that mode before this file existed (2026-12-16, 836 tests).
"""

from __future__ import annotations

import os
import shutil
import tempfile

import freeflight as ff

_OWN = "FREEFLIGHT_TEST_CACHE_OWNER"


def pytest_configure(config):
    if "PYTEST_XDIST_WORKER" not in os.environ and not os.environ.get("FREEFLIGHT_CACHE"):
        os.environ["FREEFLIGHT_CACHE"] = tempfile.mkdtemp(prefix="freeflight-test-cache-")
        os.environ[_OWN] = str(os.getpid())  # the workers inherit both
    if os.environ.get("FREEFLIGHT_CACHE", "").lower() not in ("off", "0", "no", "false"):
        ff.enable_compilation_cache(os.environ["FREEFLIGHT_CACHE"])


def pytest_unconfigure(config):
    if os.environ.get(_OWN) == str(os.getpid()):
        shutil.rmtree(os.environ["FREEFLIGHT_CACHE"], ignore_errors=True)


#: Files that take longest, run first (pytest-xdist hands whole files to the workers
#: in collection order: the longest last would leave one worker finishing alone).
FIRST = ("test_notebooks.py", "test_diagnose_hidden_effects.py", "test_noise.py", "test_profile.py", "test_batch.py",
         "test_fit_behaviour.py", "test_output_error.py", "test_diagnose_colored.py")


def pytest_collection_modifyitems(config, items):
    def rank(item):
        name = item.path.name
        return FIRST.index(name) if name in FIRST else len(FIRST)

    items.sort(key=rank)  # stable: the order within a file is kept
