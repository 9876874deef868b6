"""The persistent compilation cache, on from ``import freeflight`` (`freeflight._cache`):
a fresh process stores freeflight's programs in ``$FREEFLIGHT_CACHE``; equinox's own
setting is left as the user has it; ``FREEFLIGHT_CACHE=off`` turns it off."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import pytest

from freeflight import _cpu

SCRIPT = textwrap.dedent("""
    import json
    import freeflight as ff, jax
    from equinox import _errors
    model = ff.models.get("pitch-cubic")
    flights = ff.synthesize(model, model.example.values, stations=30, length=100, noise=0.1, seed=1)
    result = ff.fit(model, flights)
    print(json.dumps({"on": jax.config.jax_compilation_cache_dir is not None, "converged": bool(result.converged),
                      "equinox": _errors.EQX_ON_ERROR}))
""")


def run(cache):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "FREEFLIGHT_CACHE": str(cache)}
    env.pop("EQX_ON_ERROR", None)
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not _cpu.can_load_programs(), reason=f"jax {jax.__version__}: import leaves the cache off")
def test_import_turns_the_cache_on_and_leaves_equinox_alone(tmp_path):
    out = run(tmp_path / "cache")
    assert out["on"] and out["converged"]
    stored = sorted(p.name.split("-")[0] for p in (tmp_path / "cache").iterdir())
    # the solve itself (named with its environment's digest, freeflight._compiled), checks and all
    assert any(name.startswith("jit_window_") for name in stored) and "jit_solve_flight" in stored
    assert len(list((tmp_path / "cache" / "programs" / "default").glob("*.bin"))) == 2  # (freeflight._compiled)
    assert out["equinox"] == "raise"  # a user's own equinox programs keep equinox's default


def test_cache_off():
    out = run("off")
    assert not out["on"] and out["converged"]
