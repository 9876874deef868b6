"""The starting-value pieces shared by `fit` (one flight) and `fit_batch` (rows of
flights at common stations) give the same numbers either way."""

import numpy as np
import pytest

import freeflight as ff
from freeflight import _start
from freeflight.models import pitch_cubic
from problems import GEMINI

STATIONS = np.linspace(5.0, 200.0, 24)
MODEL = ff.models.get("pitch-cubic")


def rows(count=5, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        values = {**GEMINI, "alpha0": rng.uniform(3, 15), "dalpha0": rng.uniform(-0.3, 0.3)}
        out.append(ff.simulate(MODEL, values, STATIONS)["alpha"] + rng.normal(0, 0.1, STATIONS.size))
    return np.stack(out)


ALPHA = rows()


def test_a2_columns_of_rows_equal_those_of_each_flight_alone():
    together = pitch_cubic.a2_columns(STATIONS, ALPHA)  # several rows: the fairing matrix
    for b, row in enumerate(ALPHA):
        alone = pitch_cubic.a2_columns(STATIONS, row[None])  # one row: its own spline
        for name in ("C1", "C2", "C3", "C4"):
            np.testing.assert_allclose(together[name][b], alone[name][0], rtol=1e-9,
                                       atol=1e-9 * np.max(np.abs(alone[name])))


def test_carry_back_of_arrays_equals_one_flight_at_a_time():
    coefficients = dict(GEMINI)
    state = {"alpha": ALPHA[:, 0], "dalpha": np.linspace(-0.2, 0.3, len(ALPHA))}
    together = _start.carry_back(MODEL, coefficients, state, float(STATIONS[0]))
    for b in range(len(ALPHA)):
        alone = _start.carry_back(MODEL, coefficients, {k: float(v[b]) for k, v in state.items()}, float(STATIONS[0]))
        for name in MODEL.states:
            assert together[name][b] == pytest.approx(alone[name], rel=1e-13, abs=1e-13)


def test_extrapolation_of_rows_equals_one_row_at_a_time():
    together = _start.extrapolate_to_origin(STATIONS, ALPHA)
    assert together.shape == (len(ALPHA),)
    for b, row in enumerate(ALPHA):
        assert together[b] == pytest.approx(_start.extrapolate_to_origin(STATIONS, row), rel=1e-12)


def test_carry_back_from_one_station_per_flight_equals_one_flight_at_a_time():
    coefficients = dict(GEMINI)
    state = {"alpha": ALPHA[:, 0], "dalpha": np.linspace(-0.2, 0.3, len(ALPHA))}
    x_from = np.linspace(0.0, 12.0, len(ALPHA))  # the first flight starts at x = 0 already
    together = _start.carry_back(MODEL, coefficients, state, x_from)
    for b in range(len(ALPHA)):
        alone = _start.carry_back(MODEL, coefficients, {k: float(v[b]) for k, v in state.items()}, float(x_from[b]))
        for name in MODEL.states:
            assert together[name][b] == pytest.approx(alone[name], rel=1e-13, abs=1e-13)


def _flights(count, seed=0):
    """`count` flights at STATIONS, one with two gaps and one with a station moved
    (the same span and median spacing: each flight's search grid is the joint one)."""
    alpha = rows(count, seed)
    gapped, moved = alpha[0].copy(), STATIONS.copy()
    gapped[[3, 7]] = np.nan
    moved[10] += 1.0
    return ff.Flights([ff.Flight("gaps", STATIONS, {"alpha": gapped}),
                       ff.Flight("other", moved, {"alpha": alpha[1]})]
                      + [ff.Flight(f"f{i}", STATIONS, {"alpha": a}) for i, a in enumerate(alpha[2:])])


def test_oscillation_search_of_grouped_flights_equals_each_flight_alone():
    flights = _flights(6)
    together = _start.oscillation_estimate(flights, "alpha")
    assert list(together["flights"]) == list(flights.names)  # the flights' order, groups or not
    for flight in flights:
        alone = _start.oscillation_estimate(ff.Flights([flight]), "alpha")["flights"][flight.name]
        np.testing.assert_allclose(together["flights"][flight.name], alone, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("fixed", [{}, {"C2": 0.0, "C4": 0.0}, {"C1": GEMINI["C1"], "C3": GEMINI["C3"]}])
def test_eq_a2_of_grouped_flights_equals_the_flight_by_flight_system(fixed):
    """Eq. A2 on the rows of flights grouped by stations: the same solution as the
    system built flight by flight (each flight's integrals from its own spline)."""
    flights = _flights(10)  # >= MIN_FLIGHTS: the block-arrow solve
    grouped = pitch_cubic._a2_system(flights)
    assert grouped.names == tuple(flights.names)
    one_by_one = [pitch_cubic._a2_system(ff.Flights([f])) for f in flights]
    n = grouped.x.shape[1]
    pad = lambda a: np.pad(a, ((0, 0), (0, n - a.shape[1])))  # noqa: E731
    alone = pitch_cubic._A2System(grouped.names, *(np.concatenate([pad(getattr(s, k)) for s in one_by_one])
                                                  for k in ("x", "alpha", "mask")),
                                  {c: np.concatenate([pad(s.columns[c]) for s in one_by_one]) for c in grouped.columns})
    a = pitch_cubic._eq_a2(MODEL, flights, fixed, grouped)
    b = pitch_cubic._eq_a2(MODEL, flights, fixed, alone)
    assert set(a) == set(b) and len(a) >= 2 * len(flights)
    for name in a:
        assert a[name] == pytest.approx(b[name], rel=1e-7, abs=1e-10), name


def test_the_start_of_a_joint_fit_does_its_numerical_work_once_per_set_of_stations(monkeypatch):
    """No per-flight host loop: 8 or 64 flights at common stations make the same
    calls of the heuristics' numerical kernels (the rows grow, not the calls)."""
    calls = {}

    def counted(module, name):
        original = getattr(module, name)

        def wrapper(*args, **kwargs):
            calls[name] = calls.get(name, 0) + 1
            return original(*args, **kwargs)
        monkeypatch.setattr(module, name, wrapper)

    for module, name in ((pitch_cubic, "a2_columns"), (_start, "_sinusoid_rows"), (_start, "_grid_gain"),
                         (_start, "extrapolate_to_origin"), (pitch_cubic, "carry_back")):
        counted(module, name)
    counts = []
    for count in (8, 60):
        calls.clear()
        flights = ff.Flights([ff.Flight(f"f{i}", STATIONS, {"alpha": a}) for i, a in enumerate(rows(count, 1))])
        candidates = MODEL.start(MODEL, flights, {})
        _start.default_start(MODEL, flights, {})
        assert len(candidates) == 4 and all(f"alpha0[{f.name}]" in c for c in candidates[:2] for f in flights)
        counts.append(dict(calls))
    assert counts[0] == counts[1] and counts[0]["a2_columns"] == 1
