"""One compilation cache for the whole test run.

Most of the suite's time is XLA compiling the same few programs (the Gemini fit, the
batch, the diagnosis refits) in every process that needs them: the two pytest-xdist
workers, the `freeflight` command run by the CLI tests, the notebook kernels. The
run's first process to compile a program stores it in one folder
(``$FREEFLIGHT_CACHE``, made here for the run before freeflight is imported, removed
at its end); the others load it. ``import freeflight`` turns the cache on in that
folder, as it does for a user in ``~/.cache/freeflight/jax`` (`freeflight._cache`).
"""

from __future__ import annotations

import gc
import os
import shutil
import sys
import tempfile

_OWN = "FREEFLIGHT_TEST_CACHE_OWNER"

if "PYTEST_XDIST_WORKER" not in os.environ and not os.environ.get("FREEFLIGHT_CACHE"):
    os.environ["FREEFLIGHT_CACHE"] = tempfile.mkdtemp(prefix="freeflight-test-cache-")
    os.environ[_OWN] = str(os.getpid())  # the workers inherit both

import freeflight  # noqa: E402,F401  (turns the cache on in that folder)
import jax  # noqa: E402
import pytest  # noqa: E402


def _release_programs() -> None:
    """Drop every compiled program this process holds: JAX's in-memory caches and
    freeflight's memoised programs (every ``cache_clear`` of its modules).

    Each compiled program keeps its machine code in memory maps of its own (~700 for
    one fit's solve on the CPU), freed only with the program. A pytest-xdist worker
    that runs half the suite kept every program its caches held (some ninety suffice)
    and passed Linux's limit of 65,530 maps per process (``vm.max_map_count``): the next compilation crashed the
    worker (SIGSEGV in JAX's cache write, CI at 97%). The next file loads what it needs
    from the run's cache folder again."""
    jax.clear_caches()
    for name, module in list(sys.modules.items()):
        if name == "freeflight" or name.startswith("freeflight."):
            for value in list(vars(module).values()):
                clear = getattr(value, "cache_clear", None)
                if callable(clear):
                    clear()
    gc.collect()


@pytest.hookimpl(trylast=True)  # after pytest has torn down the file's fixtures
def pytest_runtest_teardown(item, nextitem):
    if nextitem is None or nextitem.path != item.path:  # the last test of its file
        _release_programs()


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
