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
