"""Compiled programs kept across processes (`freeflight._compiled`, issue 21): a fresh
process that fits a file whose shape it has seen loads the solve instead of tracing
it; files of a similar length share one program (station buckets); a damaged file,
or one JAX's own cache would have supplied without its code, is compiled again; the
program's identity is the same text in every process and refuses what has none."""

from __future__ import annotations

import collections
import csv
import functools
import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import freeflight as ff
from freeflight import _compiled, _cpu, _policy
from freeflight.data import bundled

#: The tests that load a stored program: a JAX without the step that hands LAPACK to
#: a loaded program (before jax 0.10) loads none, and freeflight compiles instead.
loads = pytest.mark.skipif(not _cpu.can_load_programs(),
                           reason=f"jax {jax.__version__} cannot load stored programs (jax 0.10 and later can)")

# -- identity ---------------------------------------------------------------------------------


def _gemini_key() -> str:
    from freeflight._fit import corrections

    problem = ff.Problem.build(ff.models.get("pitch-cubic"), ff.read_flights(bundled("gemini.csv"))).padded()
    program = corrections(problem, "levenberg-marquardt", 100)
    member = problem.member(problem.start_candidates())
    leaves = [jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype) for a in jax.tree.leaves(member)]
    return _compiled.key_of("window", program, leaves)


KEY_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from test_compiled import _gemini_key
    print(_gemini_key())
""")


def test_the_identity_of_a_solve_is_the_same_in_another_process():
    here = _gemini_key()
    assert here is not None
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", KEY_SCRIPT.format(tests=os.path.dirname(__file__))],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == here


@pytest.mark.parametrize("variable, value", [("XLA_FLAGS", "--xla_backend_optimization_level=1"),
                                             ("FREEFLIGHT_XLA_EMITTERS", "keep")])
def test_programs_compiled_under_other_xla_flags_are_not_shared(monkeypatch, variable, value):
    """XLA's flags and freeflight's compile options change the compiled code
    (optimisation level, emitters, scheduler, devices): a program stored under one
    set is not loaded under another."""
    here = _compiled.environment()
    try:
        _compiled.environment.cache_clear()
        monkeypatch.setenv(variable, f"{os.environ.get(variable, '')} {value}".strip())
        assert _compiled.environment() != here
    finally:
        monkeypatch.undo()
        _compiled.environment.cache_clear()
    assert _compiled.environment() == here


def _closing_over(value):
    def f(x):
        return x * value

    return f


class _NoFields:
    pass


def test_the_identity_writes_what_matters_and_refuses_what_has_no_text():
    assert _compiled.identity(_closing_over(2.0)) == _compiled.identity(_closing_over(2.0))
    assert _compiled.identity(_closing_over(2.0)) != _compiled.identity(_closing_over(3.0))
    assert _compiled.identity({"b": 1, "a": np.arange(3.0)}) == _compiled.identity({"a": np.arange(3.0), "b": 1})
    assert _compiled.identity(np.arange(3.0)) != _compiled.identity(np.arange(3.0) + 1e-12)
    with pytest.raises(_compiled.Unstable):
        _compiled.identity(_NoFields())
    assert _compiled.key_of("p", (_NoFields(),), []) is None  # traced in this process only


def test_a_model_file_counts_by_its_contents(tmp_path):
    path = tmp_path / "mine.py"
    path.write_text("def field(x):\n    return x\n")
    first = _compiled.identity(_import(path, "mine_a").field)
    path.write_text("def field(x):\n    return 2 * x\n")
    assert _compiled.identity(_import(path, "mine_b").field) != first.replace("mine_a", "mine_b")


MODEL_FILE = textwrap.dedent("""
    import freeflight as ff
    from freeflight.cli import load_model
    from freeflight._compiled import identity
    print(identity(load_model({spec!r})))
""")


def test_a_model_file_has_the_same_identity_in_every_process(tmp_path):
    source = tmp_path / "mine.py"
    source.write_text(textwrap.dedent("""
        import dataclasses
        import freeflight as ff

        BASE = ff.models.get("pitch-cubic")

        def field(x, state, coef, inputs):
            return BASE.vector_field(x, state, coef, inputs)

        Mine = dataclasses.replace(BASE, name="mine", vector_field=field)
    """))
    code = MODEL_FILE.format(spec=f"{source}:Mine")
    seen = set()
    for seed in ("1", "2"):  # Python's string hashes differ between the two
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONHASHSEED": seed}
        done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        seen.add(done.stdout.strip().splitlines()[-1])
    assert len(seen) == 1 and "freeflight_user_model_" in seen.pop()


def _import(path, name):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    _compiled._file_digest.cache_clear()
    return module


# -- programs ---------------------------------------------------------------------------------


def _solve(a, b, tag=0.0):
    """A small program with a LAPACK call in a loop (what the fits' programs hold);
    `tag` makes its text one of its own."""
    def body(carry):
        x, i = carry
        q, r = jnp.linalg.qr(x)
        unique = (x[0, 0] * 0.0 + tag) * 0.0  # traced: the tag stays in the program's text
        return q @ r + 1e-3 * jnp.linalg.solve(x.T @ x + jnp.eye(3), b + unique)[:, None], i + 1

    return jax.lax.while_loop(lambda carry: carry[1] < 5, body, (a, 0))[0]


ARGS = (np.eye(3) + 0.1, np.ones(3))


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(_compiled, "cache_folder", lambda: tmp_path)
    return tmp_path


def _program(folder):
    """The small program, of an identity and a text of this test's own (JAX's cache
    of the test run never holds it)."""
    tag = float(int(hashlib.sha256(str(folder).encode()).hexdigest()[:8], 16))
    return _compiled.Program("solve", functools.partial(_solve, tag=tag), str(folder))


def _stored(folder):
    return sorted((folder / "programs" / "default").glob("*.bin"))


def _run(program):
    with _compiled.timing() as times:
        out = program(*ARGS)
    return np.asarray(out[0]), times


@loads
def test_a_program_is_stored_and_loaded(folder):
    first, times = _run(_program(folder))
    assert "trace" in times and "store" in times
    assert len(_stored(folder)) == 1
    again, times = _run(_program(folder))  # a new process's program
    assert "load" in times and "trace" not in times
    np.testing.assert_array_equal(again, first)


@loads
def test_a_program_that_cannot_be_handed_lapack_compiles_instead(folder, monkeypatch):
    """Where LAPACK cannot be handed to a loaded program, a process traces and
    compiles the program it finds stored, to the same result."""
    first, _ = _run(_program(folder))
    monkeypatch.setattr(_cpu, "lapack_ready", lambda: False)
    again, times = _run(_program(folder))
    assert "trace" in times and "load" in times  # it looked, and compiled instead
    np.testing.assert_array_equal(again, first)


def test_a_jax_that_cannot_load_stores_nothing(folder, monkeypatch):
    """Where JAX cannot load a stored program (`loads`: before jax 0.10), nothing is
    written to the folder, even with the cache turned on by hand, and every process
    traces and compiles, to the same result."""
    monkeypatch.setattr(_cpu, "can_load_programs", lambda: False)
    first, times = _run(_program(folder))
    assert "trace" in times and "store" not in times and not any(folder.rglob("*"))
    again, times = _run(_program(folder))  # the next process's program
    assert "trace" in times and "load" not in times
    np.testing.assert_array_equal(again, first)


@loads
def test_a_damaged_file_is_compiled_again_and_replaced(folder):
    first, _ = _run(_program(folder))
    (path,) = _stored(folder)
    path.write_bytes(b"not an executable")
    again, times = _run(_program(folder))
    assert "trace" in times and "store" in times
    np.testing.assert_array_equal(again, first)
    third, times = _run(_program(folder))  # and stored again: the next process loads it
    assert "load" in times and "trace" not in times
    np.testing.assert_array_equal(third, first)


@loads
def test_a_new_environment_stores_its_program_although_jax_cache_has_the_same_text(folder, monkeypatch):
    """A new freeflight release (or library version) changes the environment but often
    not the program's text, which JAX's cache keys: each environment still compiles
    and stores its own executable, and the next process loads it (the programs were
    once named without the environment, and from the third environment on none was
    stored: every process traced the solve twice and took JAX's cached one)."""
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # JAX's cache keeps it too
    try:
        first, _ = _run(_program(folder))
        for release in ("1", "2", "3"):
            monkeypatch.setattr(_compiled, "environment", lambda release=release: f"freeflight {release}")
            value, times = _run(_program(folder))
            assert "store" in times, release
            np.testing.assert_array_equal(value, first)
            value, times = _run(_program(folder))  # the next process of that release
            assert "load" in times and "trace" not in times, release
            np.testing.assert_array_equal(value, first)
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)


def _programs(folder, count):
    tag = float(int(hashlib.sha256(str(folder).encode()).hexdigest()[:8], 16))
    return [_compiled.Program("solve", functools.partial(_solve, tag=tag + i), str(folder)) for i in range(count)]


@loads
def test_a_process_holds_at_most_held_programs_and_loads_a_dropped_one_again(folder, monkeypatch):
    """Every executable keeps memory maps of its own; a process that kept all it met
    passed Linux's limit of them and crashed. The least recently called beyond
    `HELD` is dropped and comes back from the folder."""
    monkeypatch.setattr(_compiled, "HELD", 2)
    monkeypatch.setattr(_compiled, "_HELD", collections.OrderedDict())
    programs = _programs(folder, 3)
    first = [_run(program)[0] for program in programs]
    assert len(_compiled._HELD) == 2
    value, times = _run(programs[0])  # dropped: loaded again, not traced
    assert "load" in times and "trace" not in times
    np.testing.assert_array_equal(value, first[0])
    value, times = _run(programs[2])  # still held
    assert not times.keys() & {"load", "trace", "compile"}
    np.testing.assert_array_equal(value, first[2])


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="counts Linux's memory maps")
def test_release_programs_gives_their_memory_back(folder):
    def maps():
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)

    _run(_programs(folder, 1)[0])  # what the first program of a process sets up once
    ff.release_programs()
    before = maps()
    programs = _programs(folder / "more", 3)
    for program in programs:
        _run(program)
    grown = maps()
    ff.release_programs()
    assert not _compiled._HELD
    assert grown > before and maps() <= before + 0.1 * (grown - before), (before, grown, maps())
    value, times = _run(programs[0])  # and it still runs: loaded (compiled where JAX cannot load)
    assert ("load" if _cpu.can_load_programs() else "trace") in times


def test_the_cache_off_keeps_programs_in_the_process(monkeypatch, tmp_path):
    monkeypatch.setattr(_compiled, "cache_folder", lambda: None)
    _, times = _run(_program(tmp_path))
    assert "store" not in times and not list(tmp_path.iterdir())


class _Lowered:
    """A stand-in for a lowered program whose XLA knows no compile option."""

    def __init__(self, error="INVALID_ARGUMENT: No such compile option: 'xla_cpu_use_fusion_emitters'"):
        self.error, self.calls = error, []

    def compile(self, compiler_options=None):
        self.calls.append(compiler_options)
        if compiler_options:
            raise RuntimeError(self.error)
        return "compiled"


def test_programs_compile_with_the_cpu_options_and_with_xla_defaults_where_it_lacks_them(monkeypatch):
    from freeflight import _cpu

    monkeypatch.setattr(_cpu, "_options_known", True)
    lowered = _Lowered()
    assert _cpu.compile_program(lowered, "cpu") == "compiled"
    assert lowered.calls == [_cpu.CPU_COMPILE_OPTIONS, None]
    assert _cpu.compile_program(lowered, "cpu") == "compiled"  # not asked again
    assert lowered.calls[2:] == [None]
    monkeypatch.setattr(_cpu, "_options_known", True)
    gpu = _Lowered()
    _cpu.compile_program(gpu, "gpu")
    assert gpu.calls == [None]  # CPU options only on the CPU
    with pytest.raises(RuntimeError, match="out of memory"):  # any other failure is the program's
        _cpu.compile_program(_Lowered("RESOURCE_EXHAUSTED: out of memory"), "cpu")


def test_a_program_compiled_with_the_cpu_options_computes_what_xla_defaults_compute(folder):
    from freeflight import _cpu

    lowered = jax.jit(_solve).lower(*ARGS)
    np.testing.assert_allclose(np.asarray(_cpu.compile_program(lowered, "cpu")(*ARGS)),
                               np.asarray(lowered.compile()(*ARGS)), rtol=1e-14, atol=1e-15)
    calls = []
    compile_program = _cpu.compile_program
    with pytest.MonkeyPatch.context() as patch:  # a program of freeflight's compiles through it
        patch.setattr(_cpu, "compile_program", lambda lowered, platform: calls.append(platform)
                      or compile_program(lowered, platform))
        _run(_program(folder))
    assert calls == [jax.default_backend()]


PROCESS = textwrap.dedent("""
    import json, sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    import freeflight, jax
    from freeflight import _compiled
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # JAX's cache keeps it too
    from test_compiled import ARGS, _solve
    with _compiled.timing() as times:
        out = _compiled.Program("solve", _solve, {folder!r})(*ARGS)  # JAX's cache: this folder's own
    print(json.dumps({{"phases": sorted(times), "value": np.asarray(out[0]).tolist()}}))
""")


def _process(folder) -> dict:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "FREEFLIGHT_CACHE": str(folder)}
    code = PROCESS.format(tests=os.path.dirname(__file__), folder=str(folder))
    done = subprocess.run([sys.executable, "-c", code], env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-2000:]}"  # -11: a crashed load
    return json.loads(done.stdout.strip().splitlines()[-1])


@loads
def test_fresh_processes_load_a_program_with_lapack_calls(tmp_path):
    """A fresh process has not registered LAPACK's handlers (no lowering ran): the
    load does, else the call crashes. Where JAX's own cache holds the program but the
    file is gone, an executable from that cache (which serialises without its code)
    is never stored: the program is compiled once more and that one stored."""
    first = _process(tmp_path)
    assert "trace" in first["phases"] and "store" in first["phases"]
    second = _process(tmp_path)
    assert "load" in second["phases"] and "trace" not in second["phases"]
    assert second["value"] == first["value"]
    shutil.rmtree(tmp_path / "programs")
    rebuilt = _process(tmp_path)  # JAX's cache has it; compiled afresh under a second name
    assert "store" in rebuilt["phases"] and any("_again" in p.name for p in tmp_path.iterdir())
    loaded = _process(tmp_path)
    assert "load" in loaded["phases"] and loaded["value"] == first["value"]


LAPACK = textwrap.dedent("""
    import json, sys
    import numpy as np
    {before}
    import jax
    from freeflight import _cpu
    assert _cpu.lapack_ready()
    seen = {{"linalg": "scipy.linalg" in sys.modules, "kept": [n for n in _cpu.SCIPY_LAPACK if n in sys.modules]}}
    a = np.arange(9.0).reshape(3, 3) + 3 * np.eye(3)
    jax_values = np.asarray(jax.jit(lambda m: jax.numpy.linalg.svd(m)[1])(a))
    import scipy.linalg
    seen["attributes"] = [hasattr(scipy.linalg, n.rpartition(".")[2]) for n in _cpu.SCIPY_LAPACK]
    seen["same"] = bool(np.allclose(jax_values, scipy.linalg.svd(a)[1], rtol=1e-13))
    print(json.dumps(seen))
""")


@loads
@pytest.mark.parametrize("before", ["", "import scipy.linalg"], ids=["alone", "scipy.linalg-first"])
def test_lapack_is_handed_to_jaxlib_without_importing_scipy_linalg(before):
    """`lapack_ready` gives jaxlib SciPy's LAPACK without importing `scipy.linalg`
    (~0.1-0.2 s of a warm one-off fit), leaves nothing of its own in ``sys.modules``,
    and a later ``import scipy.linalg`` is whole; where `scipy.linalg` came first, it
    is used as it is. A compiled SVD then computes what SciPy's does."""
    done = subprocess.run([sys.executable, "-c", LAPACK.format(before=before)], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-2000:]
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen == {"linalg": bool(before), "kept": ["scipy.linalg.cython_blas", "scipy.linalg.cython_lapack"]
                    if before else [], "attributes": [True, True], "same": True}


# -- the fit ----------------------------------------------------------------------------------


def _shorter(path, drop: int):
    """The bundled Gemini flights without each flight's last `drop` stations."""
    with open(bundled("gemini.csv")) as f:
        rows = list(csv.reader(f))
    by_flight: dict = {}
    for row in rows[1:]:
        by_flight.setdefault(row[0], []).append(row)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(rows[0])
        writer.writerows(r for flight in by_flight.values() for r in flight[: len(flight) - drop])
    return path


def test_padding_to_a_station_bucket_changes_no_fit(tmp_path, monkeypatch):
    data = _shorter(tmp_path / "gemini22.csv", 2)  # 22 stations, solved as 24
    assert _policy.station_bucket(22) == 24
    padded = ff.fit("pitch-cubic", data)
    monkeypatch.setattr(_policy, "station_bucket", lambda n: n)
    plain = ff.fit("pitch-cubic", data)
    assert padded.iterations == plain.iterations and padded.converged
    for name in plain.free:
        p, q = padded.parameters[name], plain.parameters[name]
        assert abs(p.value - q.value) <= 1e-9 * q.stderr
        assert p.stderr == pytest.approx(q.stderr, rel=1e-9)
    assert padded.sd == pytest.approx(plain.sd, rel=1e-12)
    assert all(np.shape(padded.residuals[f]["alpha"]) == (22,) for f in padded.flights.names)


FIT = textwrap.dedent("""
    import json, sys
    import freeflight as ff
    from freeflight.cli import main
    code = main(["fit", {path!r}, "--model", "pitch-cubic", "--quiet", "--timings", "--json", {out!r}, "--force"])
    print(json.dumps({{"code": code, "modules": sorted(m for m in {unwanted!r} if m in sys.modules)}}))
""")

#: What a one-off fit must not import: the tables and figures, and what the package
#: loads on first use only (`freeflight._LAZY`).
UNWANTED = ("pandas", "matplotlib", "freeflight._diagnose", "freeflight._batch", "freeflight._profile",
            "freeflight._synthesize", "freeflight.extensions")
#: What only tracing a program needs: a fit that loads its programs stored does
#: without (~0.35 s of imports); nor does it import `scipy.linalg` (~0.1-0.2 s), whose
#: LAPACK jaxlib's calls use (`freeflight._cpu.lapack_ready`).
TRACING = ("diffrax", "optimistix", "lineax", "equinox")
LOADING_SKIPS = TRACING + ("scipy.linalg",)


def _fit_process(folder, path, out) -> tuple[dict, str, dict]:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "FREEFLIGHT_CACHE": str(folder)}
    done = subprocess.run([sys.executable, "-c", FIT.format(path=str(path), out=str(out), unwanted=UNWANTED + LOADING_SKIPS)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    timings = next(line for line in done.stderr.splitlines() if "timings (s):" in line)
    return json.loads(done.stdout.strip().splitlines()[-1]), timings, json.loads(out.read_text())


@loads
def test_a_fresh_fit_process_loads_its_solve_also_for_a_file_of_another_length(tmp_path):
    """The issue's case: `freeflight fit` in fresh processes. The second call loads
    the solve the first stored (no trace, no compile), and so does the first call on
    a file whose flights have 22 stations (one bucket with 24); the command imports
    neither pandas nor matplotlib nor the parts of freeflight a fit does not use
    (`UNWANTED`), and a call that loads imports no library that only tracing needs
    (`LOADING_SKIPS`); ``--timings`` says where the time went."""
    gemini = bundled("gemini.csv")
    first, timings, result = _fit_process(tmp_path / "cache", gemini, tmp_path / "1.json")
    assert first["code"] == 0 and set(TRACING) <= set(first["modules"]) <= set(LOADING_SKIPS)
    assert " trace " in timings and " compile " in timings and "import" in timings and "total" in timings
    second, timings, again = _fit_process(tmp_path / "cache", gemini, tmp_path / "2.json")
    assert second == {"code": 0, "modules": []}
    assert " load " in timings and " trace " not in timings and " compile " not in timings
    assert again["parameters"] == result["parameters"]
    shorter = _shorter(tmp_path / "gemini22.csv", 2)
    third, timings, other = _fit_process(tmp_path / "cache", shorter, tmp_path / "3.json")
    assert third["code"] == 0 and " trace " not in timings
    assert other["parameters"] != result["parameters"] and other["status"] == "converged"


def test_what_the_package_loads_on_first_use_is_there_when_asked_for():
    """``import freeflight`` leaves the diagnosis, the batch, the profiles, ... to
    first use (`freeflight._LAZY`): each name is still an attribute (the object its
    module defines), listed by ``dir``; an unknown name is an AttributeError."""
    import importlib

    for name, module in ff._LAZY.items():
        found = importlib.import_module(module, "freeflight")
        assert getattr(ff, name) is (found if module == f".{name}" else getattr(found, name)), name
        assert name in dir(ff)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ff.nope  # noqa: B018
