"""The restricted likelihood of the residuals' AR models (`freeflight._statistics`):
its analytic gradient against central differences of its value, and the REML
estimates against an optimiser that uses no gradient."""

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.signal import lfilter

from freeflight import _statistics

# (flights, channels, orders, columns of the span, shortest series, an inert column)
PROBLEMS = [
    (1, 1, [0], 3, 20, False),
    (1, 1, [1], 2, 30, False),
    (3, 1, [3], 4, 5, True),
    (2, 2, [2, 0], 3, 8, False),
    (4, 2, [1, 4], 5, 2, True),  # series shorter than the order
    (2, 3, [10, 1, 2], 2, 12, False),
]


def _series(flights, channels, columns, shortest, inert, seed):
    """Random residual series with an orthonormal span each (one per flight and
    channel, of 40 stations at most)."""
    rng = np.random.default_rng(seed)
    data, owners = [], []
    for _ in range(flights):
        for c in range(channels):
            n = int(rng.integers(max(shortest, columns), 41))
            span, _ = np.linalg.qr(rng.normal(size=(n, columns)))
            if inert:
                span[:, 0] = 0.0
            data.append(np.concatenate([rng.normal(size=(n, 1)), span], axis=1))
            owners.append(c)
    return data, owners


@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: f"F{p[0]}-C{p[1]}-orders{'-'.join(map(str, p[2]))}")
@pytest.mark.parametrize("seed", [0, 1])
def test_the_gradient_is_that_of_the_value(problem, seed):
    flights, channels, orders, columns, shortest, inert = problem
    data, owners = _series(flights, channels, columns, shortest, inert, seed)
    theta = np.random.default_rng(seed + 10).normal(scale=0.7, size=sum(1 + o for o in orders))
    series = _statistics._series(data, owners)
    value, gradient = _statistics._restricted(theta, series, orders, gradient=True)
    assert value == _statistics._restricted(theta, series, orders)
    step = 1e-6
    central = [(_statistics._restricted(theta + e, series, orders)
                - _statistics._restricted(theta - e, series, orders)) / (2 * step)
               for e in np.eye(len(theta)) * step]
    np.testing.assert_allclose(gradient, central, rtol=1e-6, atol=1e-6 * np.max(np.abs(central)))


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9])
def test_reml_estimates_are_the_likelihood_maximum(rho):
    """Residuals of fits to AR(1) noise (SciPy's filter) of three flights: the REML
    estimates (L-BFGS-B with the gradient) are the maximum that Nelder-Mead, with
    no gradient, finds; the noise's correlation and sd are recovered within their
    sampling errors; their covariance is that of the value's second differences."""
    rng = np.random.default_rng(7)
    flights, stations, columns = 3, 120, 4
    span = np.zeros((flights, stations, 1, columns))
    r = np.zeros((flights, stations, 1))
    for f in range(flights):
        design, _ = np.linalg.qr(np.vander(np.linspace(-1, 1, stations), columns))
        noise = lfilter([1.0], [1.0, -rho], rng.normal(size=stations + 200))[200:] * 0.3  # stationary
        r[f, :, 0] = noise - design @ (design.T @ noise)  # the fit's residuals: the span projected out
        span[f, :, 0] = design
    mask = np.ones(r.shape, bool)
    _, eta, covariance = _statistics._reml(r, mask, span, np.array([1]))
    data = [np.concatenate([r[f, :, :1], span[f, :, 0]], axis=1) for f in range(flights)]
    series = _statistics._series(data, [0] * flights)
    objective = lambda theta: _statistics._restricted(theta, series, [1])  # noqa: E731
    reference = minimize(objective, eta + 0.3, method="Nelder-Mead",
                         options={"xatol": 1e-9, "fatol": 1e-12, "maxiter": 20_000}).x
    np.testing.assert_allclose(eta, reference, atol=1e-5)
    assert objective(eta) <= objective(reference) + 1e-8
    assert np.tanh(eta[1]) == pytest.approx(rho, abs=3 * np.sqrt((1 - rho**2) / (flights * stations)) + 0.02)
    n = flights * stations  # the marginal sd, 0.3 / sqrt(1 - rho^2), within 3 of its sampling errors:
    spread = 0.5 * np.sqrt(2 * (1 + rho**2) / ((1 - rho**2) * n))
    assert np.exp(eta[0]) == pytest.approx(0.3 / np.sqrt(1 - rho**2), rel=3 * spread + 0.02)
    # their covariance (twice the inverse Hessian, from the gradient) against the
    # second differences of the value
    h = np.eye(len(eta)) * 1e-4
    hessian = [[(objective(eta + a + b) - objective(eta + a - b) - objective(eta - a + b) + objective(eta - a - b))
                / (4e-8) for b in h] for a in h]
    np.testing.assert_allclose(covariance, 2 * np.linalg.inv(hessian), rtol=1e-4)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
