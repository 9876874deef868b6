"""Invariants of a fit (issue 7): property-based over flight orders and unit systems."""

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import freeflight as ff
from problems import gemini_flights

FT = 0.3048  # metres per foot
FLIGHTS = gemini_flights(seed=5)


def quiet_fit(flights, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return ff.fit("pitch-cubic", flights, **kwargs)


REFERENCE = None


def reference():
    global REFERENCE
    if REFERENCE is None:
        REFERENCE = quiet_fit(FLIGHTS)
    return REFERENCE


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.permutations(range(len(FLIGHTS))))
def test_flight_order_does_not_change_the_fit(order):
    shuffled = ff.Flights([FLIGHTS[i] for i in order])
    result = quiet_fit(shuffled)
    for name, parameter in reference().parameters.items():
        assert result.parameters[name].value == pytest.approx(parameter.value, rel=1e-5, abs=1e-10), name
    assert result.sd == pytest.approx(reference().sd, rel=1e-8)


# Eq. 2 in metres: x scales by FT, so C1, C2 and alpha' scale by 1/FT, C3, C4 by 1/FT^2.
POWERS = {"C1": 1, "C2": 1, "C3": 2, "C4": 2, "alpha0": 0, "dalpha0": 1}


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from([FT, 1 / FT, 2.0]))
def test_scaling_units_scales_coefficients_as_the_equations_say(factor):
    scaled = FLIGHTS.map(lambda f: f.replace(x=f.x * factor))
    result = quiet_fit(scaled)
    for name, parameter in reference().parameters.items():
        base = parameter.base
        expected = parameter.value / factor ** POWERS[base]
        assert result.parameters[name].value == pytest.approx(expected, rel=1e-4), name
    # atol does not scale with the units: the step sequences differ (integration error).
    assert result.sd == pytest.approx(reference().sd, rel=1e-5)


def test_station_order_in_the_file_does_not_change_the_fit(tmp_path):
    path = tmp_path / "gemini.csv"
    ff.write_flights(FLIGHTS, path)
    lines = path.read_text().splitlines()
    rng = np.random.default_rng(0)
    body = [lines[i] for i in rng.permutation(np.arange(1, len(lines)))]
    shuffled = tmp_path / "shuffled.csv"
    shuffled.write_text("\n".join([lines[0], *body]) + "\n")
    result = quiet_fit(ff.read_flights(shuffled))
    for name, parameter in reference().parameters.items():
        assert result.parameters[name].value == pytest.approx(parameter.value, rel=1e-8, abs=1e-12), name
