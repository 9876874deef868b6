"""Residual checks and the distribution tails behind them.

The tails (`freeflight._diagnose.stats`, built on `scipy.special`; `test_stats_table.py`
pins them to the values of the hand-written code they replaced) are checked against
`scipy.special` / `scipy.stats` as used directly. Each check is fed synthetic residuals with the
structure it looks for (it must fire, and say which way) and pure noise (its p-values
must be calibrated: about 5% below 0.05).
"""

import math
import types

import numpy as np
import pytest
from scipy import stats

import freeflight as ff
from freeflight._diagnose import checks
from freeflight._diagnose import stats as tails

# -- distribution tails against SciPy ------------------------------------------------------


@pytest.mark.parametrize("dfn, dfd", [(1, 5), (1, 80), (2, 37), (3, 7), (12, 400)])
@pytest.mark.parametrize("f", [0.01, 0.5, 1.0, 3.5, 40.0, 500.0])
def test_f_survival_matches_scipy(f, dfn, dfd):
    assert tails.f_sf(f, dfn, dfd) == pytest.approx(stats.f.sf(f, dfn, dfd), rel=1e-10, abs=1e-300)


@pytest.mark.parametrize("dof", [1, 4, 10, 50, 500])
@pytest.mark.parametrize("t", [-8.0, -1.5, 0.0, 0.5, 2.0, 8.0, 30.0])
def test_t_tails_match_scipy(t, dof):
    assert tails.t_sf(t, dof) == pytest.approx(stats.t.sf(t, dof), rel=1e-10, abs=1e-300)
    assert tails.t_two_sided(t, dof) == pytest.approx(2 * stats.t.sf(abs(t), dof), rel=1e-10, abs=1e-300)


@pytest.mark.parametrize("dof", [1, 3, 10, 100])
@pytest.mark.parametrize("q", [0.0, 0.5, 5.0, 30.0, 300.0])
def test_chi2_and_normal_tails_match_scipy(q, dof):
    assert tails.chi2_sf(q, dof) == pytest.approx(stats.chi2.sf(q, dof), rel=1e-10, abs=1e-300)
    assert tails.normal_sf(q - 2.0) == pytest.approx(stats.norm.sf(q - 2.0), rel=1e-12, abs=1e-300)


def test_tails_edges():
    assert tails.f_sf(0.0, 1, 10) == 1.0 and tails.f_sf(math.inf, 1, 10) == 0.0
    assert tails.chi2_sf(0.0, 3) == 1.0 and tails.t_two_sided(math.inf, 4) == 0.0


# -- the checks on synthetic residuals ------------------------------------------------------

X = np.linspace(0.0, 200.0, 60)
OMEGA = 2 * np.pi / 40.0
GRID = np.linspace(0.0, 200.0, 2001)


def _sinusoid(x, amplitude=5.0, phase=None):
    return amplitude * np.sin(OMEGA * x if phase is None else phase)


def _dense():
    return _sinusoid(GRID), 5.0 * OMEGA * np.cos(OMEGA * GRID)


def _slope(x):
    return 5.0 * OMEGA * np.cos(OMEGA * x)


def _noise(seed, n=X.size, sd=0.1):
    return np.random.default_rng(seed).normal(0.0, sd, n)


@pytest.mark.parametrize("change, story", [(0.02, "faster"), (-0.02, "more slowly")])
def test_phase_drift_fires_and_names_the_direction(change, story):
    """Data at a slightly different frequency, matched in the middle: the fit leads
    at one end and lags at the other (the paper's run 582)."""
    middle = X.mean()
    data = _sinusoid(X, phase=OMEGA * X + change * OMEGA * (X - middle))
    r = data - _sinusoid(X) + _noise(1)
    name, t, p, text = checks._phase_drift(X, r, _slope(X), *_dense(), "f alpha")
    assert name == "phase-drift" and p < 1e-6
    assert story in text
    assert ("leads the data at the early stations" in text) == (change > 0)


@pytest.mark.parametrize("curvature, trend", [(-5e-5, "lengthens"), (5e-5, "shortens")])
def test_period_drift_fires_and_names_the_trend(curvature, trend):
    """A phase error quadratic along the path: the local frequency changes linearly."""
    middle = X.mean()
    data = _sinusoid(X, phase=OMEGA * X + curvature * (X - middle) ** 2)
    r = data - _sinusoid(X) + _noise(2)
    name, t, p, text = checks._period_drift(X, r, _slope(X), "f alpha")
    assert name == "period-drift" and p < 1e-4 and trend in text


def test_amplitude_check_fires_on_residuals_growing_with_amplitude():
    envelope = np.exp(0.01 * X)
    fitted = envelope * np.sin(OMEGA * X)
    dense = np.exp(0.01 * GRID) * np.sin(OMEGA * GRID)
    dense_slope = np.gradient(dense, GRID)
    r = 0.02 * fitted**3 + _noise(3)  # a missing cubic term grows with the amplitude
    name, t, p, text = checks._amplitude(fitted, r, np.interp(X, GRID, dense_slope), dense, dense_slope, "f a")
    assert name == "amplitude" and p < 1e-4 and "nonlinear" in text


def test_bias_runs_and_ljung_box_fire_on_their_structures():
    assert checks._bias(_noise(4) + 0.1, "f a")[2] < 1e-6
    slow = 0.3 * np.sin(2 * np.pi * X / 150.0) + _noise(5)  # few long runs of one sign
    assert checks._runs(slow, "f a")[2] < 1e-4
    ar = np.zeros(X.size)
    shocks = _noise(6)
    for i in range(1, X.size):
        ar[i] = 0.8 * ar[i - 1] + shocks[i]
    assert checks._ljung_box(ar, "f a")[2] < 1e-4


def test_roll_frequency_fires_on_a_residual_at_the_roll_rate():
    model = ff.models.get("tricyclic")
    fake = types.SimpleNamespace(model=model, values_of=lambda flight: {"p": 0.05})
    r = 0.2 * np.cos(0.05 * X + 0.3) + _noise(7)
    name, statistic, p, text = checks._roll_frequency(fake, "f", X, r, "f alpha")
    assert name == "roll-frequency" and p < 1e-8 and "trim or roll" in text


def test_sd_check_compares_a_flight_with_the_others():
    loud = _noise(8, sd=0.3)
    residuals = {"a": {"alpha": loud}, "b": {"alpha": _noise(9)}, "c": {"alpha": _noise(10)}}
    fake = types.SimpleNamespace(flights=[types.SimpleNamespace(name=n) for n in residuals], residuals=residuals,
                                 model=ff.models.get("pitch-cubic"))
    name, ratio, p, text = checks._sd(fake, residuals, "a", "alpha", loud, "a alpha")
    assert ratio > 4 and p < 1e-8 and "other flights" in text
    assert checks._sd(fake, residuals, "b", "alpha", residuals["b"]["alpha"], "b alpha")[2] > 0.5


NULL_CHECKS = {
    "bias": lambda r: checks._bias(r, ""),
    "runs": lambda r: checks._runs(r, ""),
    "ljung-box": lambda r: checks._ljung_box(r, ""),
    "phase-drift": lambda r: checks._phase_drift(X, r, _slope(X), *_dense(), ""),
    "period-drift": lambda r: checks._period_drift(X, r, _slope(X), ""),
}


@pytest.mark.parametrize("name", sorted(NULL_CHECKS))
def test_checks_are_calibrated_on_white_noise(name):
    """On independent noise about 5% of p-values fall below 0.05 (400 seeds: the
    binomial 99.9% range is 2%-9%; Ljung-Box and the runs test are asymptotic)."""
    p_values = [NULL_CHECKS[name](_noise(100 + seed))[2] for seed in range(400)]
    assert 0.02 <= np.mean(np.array(p_values) < 0.05) <= 0.09
