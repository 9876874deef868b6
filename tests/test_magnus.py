"""The optional Magnus moment of the tricyclic models: held at zero unless freed.

Data: Eq. 9 with a Magnus term, integrated here by SciPy (DOP853, 1e-12) from the
equation as documented in docs/models.md, independently of the model code::

    alpha'' + A1 alpha' + A2 alpha - A3 sin px + A4 cos px + (Ix/Iy) p beta' + M p beta  = 0
    beta''  + A1 beta'  + A2 beta  + A3 cos px + A4 sin px - (Ix/Iy) p alpha' - M p alpha = 0

The truth is the case-1 motion with M = 0.02 /(ft rad): M p = 0.001/ft^2, a tenth of
A2, which changes the motion by degrees over the 200 ft.
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import freeflight as ff
from freeflight._coefficients import Reference, coefficients
from problems import RECOVERY, TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY

STATIONS = np.linspace(0.0, 200.0, 41)
MAGNUS = 0.02
REFERENCE = Reference(rho=0.0023769, S=0.0218, d=0.1667, Iy=1.2e-5)


def magnus_trajectory(coef, ic, ix_iy, stations):
    p, a1, a2, a3, a4, m = (coef[k] for k in ("p", "A1", "A2", "A3", "A4", "M"))

    def rhs(x, y):
        a, da, b, db = y
        s, c = np.sin(p * x), np.cos(p * x)
        return [da, -(a1 * da + a2 * a - a3 * s + a4 * c) - ix_iy * p * db - m * p * b,
                db, -(a1 * db + a2 * b + a3 * c + a4 * s) + ix_iy * p * da + m * p * a]

    y0 = [ic["alpha0"], ic["dalpha0"], ic["beta0"], ic["dbeta0"]]
    solution = solve_ivp(rhs, (0.0, stations[-1]), y0, method="DOP853", t_eval=stations, rtol=1e-12, atol=1e-12)
    return solution.y[0], solution.y[2]


def flight_with(magnus, name="magnus"):
    alpha, beta = magnus_trajectory({**TRICYCLIC, "M": magnus}, TRICYCLIC_IC, TRICYCLIC_IX_IY, STATIONS)
    return ff.Flight(name, STATIONS, {"alpha": alpha, "beta": beta, "Ix_Iy": np.full(STATIONS.size, TRICYCLIC_IX_IY)})


@pytest.fixture(scope="module")
def magnus_flight():
    return flight_with(MAGNUS)


@pytest.fixture(scope="module")
def freed(magnus_flight):
    return ff.fit("tricyclic", magnus_flight, free=["M"])


def test_the_magnus_term_changes_the_motion(magnus_flight):
    plain = flight_with(0.0)
    assert np.max(np.abs(magnus_flight.columns["alpha"] - plain.columns["alpha"])) > 1.0


def test_freed_magnus_is_recovered(freed):
    assert freed.converged, freed.message
    assert "M" in freed.free
    truth = {**TRICYCLIC, "M": MAGNUS, **{f"{k}[magnus]": v for k, v in TRICYCLIC_IC.items()}}
    for name, value in truth.items():
        assert freed.parameters[name].value == pytest.approx(value, rel=RECOVERY), name
    assert freed.sd < 1e-4


def test_held_magnus_is_absent(magnus_flight):
    """Held (the default), M is no unknown: fixed at 0 and not in the free list (no
    Magnus row in the coefficient table then: test_coefficients)."""
    layout = ff.Problem.build(ff.models.get("tricyclic"), magnus_flight).layout
    assert "M" not in layout.free
    assert layout.fixed == {"M": 0.0}
    assert ff.Problem.build(ff.models.get("tricyclic"), magnus_flight, free=["M"]).layout.fixed == {}


def test_freed_magnus_appears_in_the_coefficient_table(freed):
    assert "Cm_p_alpha" in freed.coefficients(REFERENCE)


def test_magnus_coefficient_from_the_fit(freed):
    """Cm_p_alpha = -f (2 Iy / (rho S d^2)) M, f = 2 for qd/2V, 1 for qd/V."""
    rate = 2 * REFERENCE.Iy / (REFERENCE.rho * REFERENCE.S * REFERENCE.d**2)
    for convention, factor in (("qd/2V", 2.0), ("qd/V", 1.0)):
        row = coefficients(freed, REFERENCE, convention=convention)["Cm_p_alpha"]
        assert row.value == pytest.approx(-factor * rate * MAGNUS, rel=1e-6)
        assert row.stderr == pytest.approx(factor * rate * freed.parameters["M"].stderr, rel=1e-9)


def test_no_spurious_magnus_when_there_is_none():
    result = ff.fit("tricyclic", flight_with(0.0, name="plain"), free=["M"])
    assert result.converged, result.message
    assert abs(result.parameters["M"].value) < 1e-7
    assert result.parameters["A2"].value == pytest.approx(TRICYCLIC["A2"], rel=1e-6)

