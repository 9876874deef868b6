"""`fit_batch`: many independent fits in one compiled call must give what single
fits give, keep failures to themselves, and not depend on chunking or sharding."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

import freeflight as ff
import problems
import reference_equations as ref
from freeflight import _batch, _start
from freeflight import _policy as policy
from freeflight.models import pitch_cubic
from freeflight._errors import DataError, ParameterError

COEFFICIENTS = ("C1", "C2", "C3", "C4")
STATIONS = np.linspace(5.0, 200.0, 24)
NOISE = 0.1


def pitch_flights(count=6, seed=3, noise=NOISE, stations=STATIONS):
    """Eq. 2 flights around the Gemini truth (exact SciPy trajectories + noise)."""
    rng = np.random.default_rng(seed)
    flights = []
    for i in range(count):
        coef = {k: v * (1 + 0.1 * rng.standard_normal()) for k, v in problems.GEMINI.items()}
        ic = {"alpha0": rng.uniform(5, 15) * rng.choice([-1, 1]), "dalpha0": rng.uniform(-0.3, 0.3)}
        alpha = ref.trajectory_pitch_cubic(coef, ic, stations) + rng.normal(0.0, noise, stations.size)
        flights.append(ff.Flight(f"shot{i}", stations, {"alpha": alpha}))
    return flights


def noise_flight(seed=11):
    rng = np.random.default_rng(seed)
    return ff.Flight("noise", STATIONS, {"alpha": rng.normal(0.0, 5.0, STATIONS.size)})


GOOD = pitch_flights()
BATCH = GOOD + [noise_flight()]  # 7 flights, padded to 8 members


@pytest.fixture(scope="module")
def batch():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ff.fit_batch("pitch-cubic", BATCH, rescue=False)


@pytest.fixture(scope="module")
def singles():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return {f.name: ff.fit("pitch-cubic", f) for f in GOOD}


def single_parameter(single: ff.FitResult, flight: str, base: str) -> ff.Parameter:
    return single.parameters[single.problem.layout.name_used(base, flight)]


#: Batch and single fits integrate with different step sequences (shared steps, a
#: flight's company in its chunk), so each minimises its own discretisation of the
#: sum of squares: at the default integration tolerance (1e-6) their values differ by
#: up to ~1e-3 standard errors (measured), statistically the same fit.
AGREE = 5e-3  # standard errors


def close(batch_values: dict, single: ff.FitResult, flight: str, within: float = AGREE):
    for base, value in batch_values.items():
        expected = single_parameter(single, flight, base)
        assert abs(value - expected.value) <= within * expected.stderr, (base, value, expected)


@pytest.mark.parametrize("flight", [f.name for f in GOOD])
def test_batch_equals_single_fits(batch, singles, flight):
    single, record = singles[flight], batch[flight]
    assert single.converged and record.converged and record.status == "converged"
    close(record.values, single, flight)
    assert record.sd == pytest.approx(single.sd, rel=1e-4)
    for base, stderr in record.stderr.items():
        assert stderr == pytest.approx(single_parameter(single, flight, base).stderr, rel=1e-4)
    assert record.n_observations == single.n_observations


def test_failed_flight_is_marked_and_spoils_nothing(batch, singles):
    record = batch["noise"]
    # Pure noise: whatever the solver did, no numbers are offered as estimates.
    assert not record.converged or record.status == "converged"
    if not record.converged:
        assert all(math.isnan(v) for v in record.values.values())
        assert all(math.isnan(v) for v in record.stderr.values())
        assert all(math.isfinite(v) for v in record.best.values())
    assert batch.converged.tolist()[:-1] == [True] * len(GOOD)


def test_absurd_guess_fails_alone_and_chunking_changes_nothing(batch):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunked = ff.fit_batch("pitch-cubic", BATCH, guess={"C3[shot2]": -5.0}, chunk_size=4, rescue=False)
    assert chunked.info["chunk_size"] == 4  # four slots: seven flights queue through them
    assert chunked["shot2"].status == "start-failed" and not chunked["shot2"].converged
    assert np.all(np.isnan(chunked.values[2])) and np.all(np.isnan(chunked.stderr[2]))
    others = [i for i in range(len(GOOD)) if i != 2]
    # Chunks change a flight's company, so its shared steps: equal to within the
    # integration's noise (`AGREE`).
    assert np.all(np.abs(chunked.values[others] - batch.values[others]) <= AGREE * batch.stderr[others])
    assert chunked.converged[others].all()


def test_a_failing_guess_is_rescued_from_the_data_based_start(batch, singles):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rescued = ff.fit_batch("pitch-cubic", GOOD, guess={"C3[shot2]": -5.0})
    assert rescued.info["rescued"] >= 1 and rescued.converged.all()
    close(rescued["shot2"].values, singles["shot2"], "shot2")


def test_progress_is_reported_as_the_queue_advances():
    """Every window of the queue reports (a window holds one member per slot)."""
    calls = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ff.fit_batch("pitch-cubic", pitch_flights(count=20, seed=8), chunk_size=4, rescue=False,
                              progress=lambda d, n: calls.append((d, n)))
    assert calls[0] == (0, 20) and calls[-1] == (20, 20) and len(calls) >= 5
    assert all(n == 20 for _, n in calls) and [d for d, _ in calls] == sorted(d for d, _ in calls)
    assert len(result) == 20


#: Two devices x 64 flights: each device's queue fills its 64 slots (where batched
#: LAPACK calls on two devices at once once deadlocked).
SHARDED = pitch_flights(count=128, seed=5)


def test_sharding_over_two_host_devices_gives_the_same_answers(tmp_path):
    """A fresh process with two CPU devices (`use_cpu_cores`, before JAX starts),
    each running a queue of 64 flights side by side, gives what one device gives
    (in the same process): the same statuses, values equal to within the
    integration's noise (`AGREE`: a flight's company in the slots, which shares its
    step sequence, differs). Three calls in a row: batched LAPACK factorisations on
    both devices at once deadlocked on the second or third (`policy.per_member`
    makes one call per member, as a jaxpr test in this file checks)."""
    data = tmp_path / "flights.csv"
    ff.write_flights(ff.Flights(SHARDED), data)
    script = textwrap.dedent(f"""
        import json, warnings
        import freeflight as ff
        assert ff.use_cpu_cores(2) == 2
        import jax
        warnings.simplefilter("ignore")
        assert len(jax.devices()) == 2, jax.devices()
        flights = ff.read_flights({str(data)!r})
        runs = [ff.fit_batch("pitch-cubic", flights, chunk_size=64, rescue=False) for _ in range(3)]
        one = ff.fit_batch("pitch-cubic", flights, chunk_size=64, rescue=False, devices=jax.devices()[:1])
        print(json.dumps({{"values": runs[0].best.tolist(), "status": list(runs[0].status),
                          "devices": runs[0].info["devices"], "repeat": [list(r.status) for r in runs],
                          "one": {{"values": one.values.tolist(), "stderr": one.stderr.tolist(),
                                  "status": list(one.status), "devices": one.info["devices"]}}}}))
    """)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    # The devices come from use_cpu_cores alone; the suite's compiler flags stay (conftest).
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2 and out["one"]["devices"] == 1
    assert all(status == out["status"] for status in out["repeat"])
    one = {k: np.array(v, dtype=float) for k, v in out["one"].items() if k in ("values", "stderr")}
    assert out["status"] == out["one"]["status"]
    ok = np.array([s == "converged" for s in out["one"]["status"]])
    assert ok.mean() > 0.95
    # A member that stalls at the integration's resolution is converged within
    # `policy.RESOLUTION` standard errors of its minimum, in either company.
    within = 2 * policy.RESOLUTION
    assert np.all(np.abs(np.array(out["values"])[ok] - one["values"][ok]) <= within * one["stderr"][ok])


LAPACK = re.compile(r"^\s*(?P<out>[^=\n]*) = (svd|qr|geqrf|householder_product|cholesky|lu|eigh|triangular_solve)[\[ ]",
                    re.M)


@pytest.mark.parametrize("solver", ["levenberg-marquardt", "damped-gauss-newton", "gauss-newton"])
def test_the_batched_corrections_make_one_lapack_call_per_member(solver):
    """Every factorisation inside the corrections of a batch runs per member
    (`policy.per_member`): jaxlib's batched LAPACK kernels, run on two devices at
    once, deadlocked (see `SHARDED`). The jaxpr of a 4-slot program holds no
    factorisation with a batch axis (outputs of at most 2 dimensions)."""
    import equinox as eqx

    from freeflight import _corrections, _fit

    problem = ff.Problem.build(ff.models.get("pitch-cubic"), ff.Flights(SHARDED[:1]))
    corrections = _fit.corrections(problem, solver, 5, slots=4)
    window = _corrections.stack([problem.member(problem.start_candidates())] * 4)
    slots = _corrections._idle_slots(corrections, window)
    jaxpr = str(eqx.filter_make_jaxpr(lambda *a: _corrections._run_window(corrections, *a))(
        slots, window, np.arange(4), np.asarray(4), np.asarray(True))[0])
    calls = [m.group("out") for m in LAPACK.finditer(jaxpr)]
    assert calls, "no factorisation found: the pattern no longer matches the jaxpr"
    shapes = [shape for out in calls for shape in re.findall(r"f64\[([\d,]*)\]", out)]
    assert max(len(shape.split(",")) for shape in shapes) <= 2, calls


def test_use_cpu_cores_after_jax_started_names_the_problem():
    import jax

    jax.devices()  # started here with one CPU device (or more, from XLA_FLAGS)
    started = len(jax.devices("cpu"))
    assert ff.use_cpu_cores(started) == started  # what is already so is fine
    with pytest.raises(ff.FreeflightError, match="too late: JAX already runs with"):
        ff.use_cpu_cores(started + 1)


def test_vectorised_start_equals_the_single_fit_heuristic():
    """The batch start's candidates are the single fit's linear Eq. A2 solution and the
    flight's damped sinusoid (on a coarser grid: equal to a fraction of its step)."""
    flights = GOOD[:3]
    model = ff.models.get("pitch-cubic")
    alpha = np.stack([f.columns["alpha"] for f in flights])
    candidates = model.batch_start(model, STATIONS, {"alpha": alpha}, {})
    assert len(candidates) == 2
    for i, flight in enumerate(flights):
        linear = pitch_cubic._eq_a2(model, [flight], {"C2": 0.0, "C4": 0.0})
        for base, values in candidates[0].items():
            name = base if base in COEFFICIENTS else f"{base}[{flight.name}]"
            assert values[i] == pytest.approx(linear[name], rel=1e-7, abs=1e-10), (base, i)
        omega, sigma, a, b = _start.oscillation_estimate(ff.Flights([flight]), "alpha")["flights"][flight.name]
        assert candidates[1]["C3"][i] == pytest.approx(omega**2 + sigma**2, rel=0.02)
        assert candidates[1]["alpha0"][i] == pytest.approx(a, rel=0.05, abs=0.05)


def test_each_flight_starts_from_its_better_candidate(batch):
    """The compiled solve ranks each flight's candidates (`Model.batch_start`) by their
    sum of squares, as `Problem.starting_values` does."""
    model = ff.models.get("pitch-cubic")
    alpha = np.stack([f.columns["alpha"] for f in GOOD])
    candidates = model.batch_start(model, STATIONS, {"alpha": alpha}, {})
    for i, flight in enumerate(GOOD):
        problem = ff.Problem.build(model, [flight])
        rows = [np.array([c[problem.layout.base[n]][i] if problem.layout.base[n] in c else 0.0 for n in problem.free])
                for c in candidates]  # the linear candidate leaves C2 = C4 = 0
        ssr = [problem._ssr(row) for row in rows]
        np.testing.assert_allclose(batch.start[i], rows[int(np.argmin(ssr))], rtol=1e-12)


def test_result_tables(batch):
    frame = batch.to_dataframe()
    assert list(frame.index) == [f.name for f in BATCH]
    assert {"converged", "status", "iterations", "sd", "C3", "C3_stderr"} <= set(frame.columns)
    record = json.loads(json.dumps(batch.to_dict()))  # JSON-ready, NaN as null
    assert record["n_flights"] == 7 and record["flights"][0]["values"]["C3"] == pytest.approx(batch.values[0, 2])
    assert "| C3 |" in batch.summary() and f"converged: {batch.n_converged} of 7" in batch.summary()
    np.testing.assert_array_equal(batch.value("C3"), batch.values[:, 2])
    assert batch[0].name == "shot0"
    with pytest.raises(ParameterError):
        batch["nope"]
    with pytest.raises(ValueError):
        batch.values[0, 0] = 1.0  # read-only


def test_fixed_values_per_flight():
    model = ff.models.get("pitch-cubic")
    plan = _batch._plan(model, 3, {"C4": [1e-5, 2e-5, 3e-5], "C2": 0.0}, (), None)
    assert tuple(plan.free_bases) == ("C1", "C3", "alpha0", "dalpha0")
    fixed = dict(zip(plan.fixed_bases, plan.fixed_values.T))
    np.testing.assert_array_equal(fixed["C4"], [1e-5, 2e-5, 3e-5])
    np.testing.assert_array_equal(fixed["C2"], [0.0, 0.0, 0.0])
    table = _batch._guess_table({"C3": [0.01, 0.02, 0.03], "alpha0[b]": 4.0, "alpha0": 1.0}, plan, ("a", "b", "c"))
    np.testing.assert_array_equal(table[:, 1], [0.01, 0.02, 0.03])
    np.testing.assert_array_equal(table[:, 2], [1.0, 4.0, 1.0])  # a bracketed guess beats the base name
    assert np.isnan(table[:, 0]).all()


@pytest.mark.parametrize("call, error", [
    (dict(fix={"C3[shot0]": 0.02}), ParameterError),
    (dict(solver="dogleg"), ParameterError),
    (dict(guess={"C9": 1.0}), ParameterError),
    (dict(fix={"C4": [0.0, 1.0]}), ParameterError),
])
def test_bad_arguments(call, error):
    with pytest.raises(error):
        ff.fit_batch("pitch-cubic", GOOD, **call)


def test_too_few_stations_names_the_flight():
    short = ff.Flight("short", STATIONS[:5], {"alpha": np.ones(5) * 3})
    with pytest.raises(DataError, match="short"):
        ff.fit_batch("pitch-cubic", GOOD[:1] + [short])


def test_a_flight_of_absurd_values_fails_alone_among_many():
    """One flight whose measurements are 1e300 among 40 good ones: it fails with its
    own status, the others converge as they would without it (the whole batch once
    raised LinAlgError)."""
    good = pitch_flights(count=40, seed=7)
    absurd = ff.Flight("absurd", STATIONS, {"alpha": np.full(STATIONS.size, 1e300)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ff.fit_batch("pitch-cubic", good[:20] + [absurd] + good[20:])
        alone = ff.fit_batch("pitch-cubic", good)
    record = result["absurd"]
    assert not record.converged and record.status == "refused"  # beyond the magnitude limit: not fitted
    assert all(math.isnan(v) for v in record.values.values())
    others = [i for i, name in enumerate(result.flights) if name != "absurd"]
    assert result.converged[others].all()
    # Its presence shifts the others' company in the slots (shared steps): equal to
    # within the integration's noise.
    assert np.all(np.abs(result.values[others] - alone.values) <= 2 * AGREE * alone.stderr)


def test_stragglers_do_not_hold_the_queue():
    """Flights needing many iterations (here: started far off by a guess) finish in
    their own time: the rest of the queue flows past them, and every flight gets
    what its single fit from the same start gets."""
    rng = np.random.default_rng(11)
    flights = []
    for i in range(12):
        coef = {k: v * (1 + 0.1 * rng.standard_normal()) for k, v in problems.GEMINI.items()}
        ic = {"alpha0": rng.uniform(4, 18) * rng.choice([-1, 1]), "dalpha0": rng.uniform(-0.3, 0.3)}
        alpha = ref.trajectory_pitch_cubic(coef, ic, STATIONS) + rng.normal(0.0, 0.3, STATIONS.size)
        flights.append(ff.Flight(f"mixed{i}", STATIONS, {"alpha": alpha}))
    far = {f"C3[mixed{i}]": 0.3 * problems.GEMINI["C3"] for i in (0, 5)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batch = ff.fit_batch("pitch-cubic", flights, chunk_size=4, guess=far)
        singles = [ff.fit("pitch-cubic", f, guess={k.split("[")[0]: v for k, v in far.items() if f.name in k})
                   for f in flights]
    assert batch.iterations.max() >= 2 * np.median(batch.iterations)  # some stragglers
    for i, (flight, single) in enumerate(zip(flights, singles)):
        assert batch.converged[i] == single.converged
        if single.converged:
            close(batch[i].values, single, flight.name, within=2 * AGREE)
