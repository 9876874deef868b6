"""Maximum-likelihood output error with per-channel noise, the HFB-320 case as a user
would run it (issue #15), against an independent SciPy reference.

`aircraft_reference` simulates a linear longitudinal aircraft: 4 states (V, alpha, q,
theta), 11 coefficients, 7 channels in 5 units (m/s, rad, rad/s, rad/s^2, m/s^2)
whose noise differs by a factor of 100, and 2 step-like inputs (a 3-2-1-1 elevator,
a throttle step) given at the samples and interpolated linearly. Its SciPy reference
fits the coefficients and the 4 initial states (15 unknowns) by maximum likelihood
with unknown per-channel noise; freeflight must land on the same solution.

The reference is checked first (sensitivities against finite differences, the truth
recovered), then the reason for the per-channel noise is documented (an unweighted
fit lands many standard errors off), then freeflight's ``noise="per-channel"`` fit is
compared with the reference. SciPy only, but for the last test.
"""

import functools
import inspect
import os
import sys

import numpy as np
import pytest

import freeflight as ff

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import aircraft_reference as ar  # noqa: E402

SEED = 0


@functools.lru_cache(maxsize=None)
def data() -> dict:
    return ar.make_data(SEED)


def start() -> dict:
    """The user's start: coefficients 20% off the truth, states from the first samples."""
    return ar.perturbed_start(data())


@functools.lru_cache(maxsize=None)
def mle() -> dict:
    return ar.mle_reference(data(), start())


@functools.lru_cache(maxsize=None)
def lsq() -> dict:
    return ar.lsq_reference(data(), start())


def test_reference_sensitivities_match_finite_differences():
    # The reference's Jacobian (hand-derived forward sensitivity equations) against
    # forward differences of the separately coded truth simulation, every unknown.
    d = data()
    values = {**ar.TRUTH, **ar.X0}
    y, dy = ar.simulate_with_sensitivities(values, d["t"], d["de"], d["dt"])
    sigma = np.array([ar.SIGMAS[c] for c in ar.CHANNELS])

    def simulate(v):
        out = ar.simulate_truth({n: v[n] for n in ar.COEFFICIENTS}, d["t"], d["de"], d["dt"],
                                {n: v[n] for n in ar.INITIAL})
        return np.stack([out[c] for c in ar.CHANNELS], axis=1)

    base = simulate(values)
    np.testing.assert_allclose(base / sigma, y / sigma, rtol=0, atol=1e-9)  # both integrations agree
    for k, name in enumerate(ar.PARAMETERS):
        step = 1e-6 * max(abs(values[name]), 1e-3)
        difference = (simulate({**values, name: values[name] + step}) - base) / step
        error = np.linalg.norm((difference - dy[:, :, k]) / sigma) / np.linalg.norm(dy[:, :, k] / sigma)
        assert error < 1e-4, (name, error)


def test_reference_recovers_truth():
    d, reference = data(), mle()
    truth = d["truth"]
    z = {n: (reference["values"][n] - truth[n]) / reference["stderr"][n] for n in ar.PARAMETERS}
    assert max(map(abs, z.values())) < 3.0, z
    # The ML sigmas estimate the simulated noise (601 samples: 2.9% relative scatter).
    for channel in ar.CHANNELS:
        assert reference["sigmas"][channel] == pytest.approx(ar.SIGMAS[channel], rel=0.1), channel
    # A maximum of the likelihood: the weighted normal equations hold at the final
    # sigmas (a Gauss-Newton step from the solution is a vanishing fraction of a
    # standard error).
    problem = ar._Problem(d)
    p = np.array([reference["values"][n] for n in ar.PARAMETERS])
    residuals, J = problem.evaluate(p)
    weights = 1.0 / np.array([reference["sigmas"][c] for c in ar.CHANNELS])
    rw = (residuals * weights).ravel()
    Jw = (J * weights[None, :, None]).reshape(rw.size, -1)
    step = np.linalg.lstsq(Jw, -rw, rcond=None)[0]
    stderr = np.array([reference["stderr"][n] for n in ar.PARAMETERS])
    assert np.max(np.abs(step) / stderr) < 1e-3
    # ... and the sigmas are the root mean square residuals there (the relaxation's fixed point).
    np.testing.assert_allclose(np.sqrt(np.mean(residuals**2, axis=0)), 1.0 / weights, rtol=1e-5)


def test_unweighted_fit_is_wrong():
    # Fitted with every channel weighed alike in its own unit, V (0.2 m/s) and the
    # accelerations (0.05 m/s^2) drown the angles and rates (0.002 rad, 0.003 rad/s):
    # the fit lands many of the maximum-likelihood standard errors away from the
    # maximum-likelihood solution, and its own spread is several times wider.
    reference, unweighted = mle(), lsq()
    distance = {n: (unweighted["values"][n] - reference["values"][n]) / reference["stderr"][n]
                for n in ar.PARAMETERS}
    worst = max(distance, key=lambda n: abs(distance[n]))
    assert abs(distance[worst]) > 5.0, distance
    widening = {n: unweighted["stderr_sandwich"][n] / reference["stderr"][n] for n in ar.PARAMETERS}
    assert min(widening.values()) > 1.0 - 1e-6, widening  # the ML solution is the efficient one
    assert max(widening.values()) > 5.0, widening


def _fit_accepts(*names) -> bool:
    return all(n in inspect.signature(ff.fit).parameters for n in names)


def _parameter(result, base):
    (found,) = [p for p in result.parameters.values() if p.base == base]
    return found


@pytest.mark.skipif(not _fit_accepts("noise", "interpolation"),
                    reason="ff.fit has no noise=/interpolation= yet (issue #15)")
def test_per_channel_fit_matches_output_error_reference():
    d, reference = data(), mle()
    options = {"restart": False} if _fit_accepts("restart") else {}
    result = ff.fit(ar.freeflight_model(), ar.freeflight_flights(d), noise="per-channel",
                    interpolation={"de": "linear", "dt": "linear"}, guess=start(), **options)
    assert result.converged, (result.status, result.message, result.warnings)
    # freeflight scales its covariance by chi2_w / (n - p) = n / (n - p) at the ML sigmas.
    scale = np.sqrt(ar.DOF_FACTOR)
    for name in ar.PARAMETERS:
        parameter = _parameter(result, name)
        value, stderr = reference["values"][name], reference["stderr"][name]
        assert abs(parameter.value - value) < 0.5 * stderr, (name, parameter.value, value, stderr)
        white = getattr(parameter, "stderr_white", None)
        white = parameter.stderr if white is None else white
        assert white == pytest.approx(scale * stderr, rel=0.05), (name, white, scale * stderr)
    for channel in ar.CHANNELS:
        assert result.noise[channel] == pytest.approx(reference["sigmas"][channel], rel=0.03), channel
