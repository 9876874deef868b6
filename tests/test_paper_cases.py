"""The paper's cases 1 and 2, against exact trajectories from the SciPy reference."""

import warnings

import pytest

import freeflight as ff
from problems import GEMINI, GEMINI_NOISE, RECOVERY, TRICYCLIC, TRICYCLIC_IC, gemini_flights, offset_guess, tricyclic_flight


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_case1_linear_tricyclic_recovers_all_nine_unknowns(seed):
    """Every one of the nine unknowns starts >= 20% off; the fit recovers all to RECOVERY
    relative, the sd falls to <= 0.001 deg within 8 iterations (paper: 7.33, 2.97, 0.92,
    0.104, 0.001 deg)."""
    flight = tricyclic_flight()
    guess = offset_guess({**TRICYCLIC, **TRICYCLIC_IC}, 0.2, flight="case1", seed=seed)  # 20-30% off
    result = ff.fit("tricyclic", flight, guess=guess, restart=False)  # the corrections from the guess alone
    assert result.converged, result.message
    for name, value in {**TRICYCLIC, **{f"{k}[case1]": v for k, v in TRICYCLIC_IC.items()}}.items():
        assert result.parameters[name].value == pytest.approx(value, rel=RECOVERY), name
    assert result.sd <= 0.001
    first_below = next(i for i, sd in enumerate(result.sd_history) if sd <= 0.001)
    assert first_below <= 8, result.sd_history
    assert result.sd_history[0] > 1.0  # it really started far off


def test_case1_needs_no_guess():
    result = ff.fit("tricyclic", tricyclic_flight())
    assert result.converged
    assert result.parameters["A2"].value == pytest.approx(TRICYCLIC["A2"], rel=1e-6)


def _gemini_fit(seed):
    """The fit and the RMS of the noise that this seed actually added."""
    flights, noise = gemini_flights(seed=seed, return_noise=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return ff.fit("pitch-cubic", flights), noise


def test_case2_gemini_four_flights_twelve_unknowns():
    result, noise = _gemini_fit(seed=0)
    assert result.converged, result.message
    assert len(result.free) == 12
    assert result.sd == pytest.approx(noise, rel=0.15)
    assert result.sd == pytest.approx(GEMINI_NOISE, rel=0.15)
    assert result.sd_history[-1] == pytest.approx(result.sd)
    assert all(b <= a * (1 + 1e-9) for a, b in zip(result.sd_history, result.sd_history[1:]))


def test_case2_standard_errors_cover_the_truth_over_20_seeds():
    """Over 20 noise seeds the true coefficients lie within 3 reported standard errors
    in at least 19, and the sd is within 15% of the noise each seed added. (Against
    the nominal 0.74 deg the sd of 84 degrees of freedom scatters by 7.7% (1 sigma),
    so some of 20 seeds fall outside 15% by chance alone; the realised noise is the
    fair yardstick.)"""
    covered = 0
    for seed in range(20):
        result, noise = _gemini_fit(seed)
        assert result.converged, (seed, result.message)
        assert result.sd == pytest.approx(noise, rel=0.15), seed
        inside = all(abs(result.parameters[c].value - v) <= 3 * result.parameters[c].stderr for c, v in GEMINI.items())
        covered += inside
    assert covered >= 19
