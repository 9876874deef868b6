"""Case 3 (paper, "Linear Aerodynamics, Variable Density"): Eq. 10 through a density
that falls by a factor of 3 along the range, and the bad inputs of known profiles.

Exact data from the independent SciPy integration `trajectory_tricyclic_density`
(DOP853, 1e-12), with rho(x) = exp(-x ln 3 / L): 1 at x = 0, 1/3 at x = L = 200 ft,
path mean (1 - 1/3) / ln 3 = 0.607. The angles are measured every 5 ft; the density
is given every foot, on extra rows whose channels are empty (NaN), so that the
framework's cubic spline matches rho to ~1e-9 relative, and to ~1e-8 at the ends,
where the end slopes are only third-order accurate (at 5 ft, the error there would
show in the initial rates at ~2e-6).

The truth is `tricyclic`'s case-1 motion with B = A / 0.607 except a lighter damping,
B1 = 0.004/ft (B1 * mean density = 0.0024/ft). As the density falls the oscillation
slows and its amplitude grows (an adiabatic invariant: amplitude ~ rho^(-1/4)), which
a constant-density fit can only read as less damping: it finds A1 about 68% below
B1 * mean density, while its static moment A2 stays within 3% of B2 * mean density
(the frequency averages sqrt(rho), whose mean squared is 0.592 against 0.607). That
is the paper's statement (moment slope -0.321 vs -0.316, damping -6.37 vs -4.0).
"""

import numpy as np
import pytest

import freeflight as ff
import reference_equations as ref
from problems import RECOVERY, TRICYCLIC_IC, offset_guess

LENGTH = 200.0
STATIONS = np.linspace(0.0, LENGTH, 41)  # measured
ROWS = np.linspace(0.0, LENGTH, 201)  # density known
IX_IY = 0.6
TRUTH = {"p": 0.05, "B1": 0.004, "B2": 0.0165, "B3": 0.0033, "B4": -0.00165}
MEAN_DENSITY = (1 - 1 / 3) / np.log(3.0)


def density(x):
    return np.exp(-np.asarray(x) / LENGTH * np.log(3.0))


def case3_flight(name="case3"):
    alpha, beta = ref.trajectory_tricyclic_density(TRUTH, TRICYCLIC_IC, IX_IY, density, STATIONS)
    measured = np.isin(ROWS, STATIONS)
    assert measured.sum() == STATIONS.size

    def on_rows(values):
        column = np.full(ROWS.size, np.nan)
        column[measured] = values
        return column

    return ff.Flight(name, ROWS, {"alpha": on_rows(alpha), "beta": on_rows(beta), "Ix_Iy": np.full(ROWS.size, IX_IY),
                                  "density": density(ROWS)})


@pytest.fixture(scope="module")
def flight():
    return case3_flight()


@pytest.fixture(scope="module")
def density_fit(flight):
    return ff.fit("tricyclic-density", flight)


@pytest.fixture(scope="module")
def constant_density_fit(flight):
    return ff.fit("tricyclic", flight)


def test_density_profile_falls_by_three(flight):
    x, rho = flight.profile("density")
    assert rho[0] / rho[-1] == pytest.approx(3.0)
    assert np.isfinite(flight.columns["alpha"]).sum() == STATIONS.size
    assert np.trapezoid(rho, x) / LENGTH == pytest.approx(MEAN_DENSITY, rel=1e-3)


def test_tricyclic_density_recovers_every_coefficient_from_its_own_start(density_fit):
    """No guess: the model's start (the constant-density estimate over the mean
    density) is enough; every one of the nine unknowns to `RECOVERY` relative, and the sd
    falls to 0.002 deg or below (paper: 4.99, 1.37, 0.13, 0.002 deg)."""
    result = density_fit
    assert result.converged, result.message
    truth = {**TRUTH, **{f"{k}[case3]": v for k, v in TRICYCLIC_IC.items()}}
    assert set(result.free) == set(truth)
    for name, value in truth.items():
        assert result.parameters[name].value == pytest.approx(value, rel=RECOVERY), name
    assert result.sd <= 0.002
    assert result.sd_history[0] > 1.0  # the start is an average, far from the motion
    # Monotone while above the default integration's resolution (~1e-4 deg); below it
    # the fit tightens the integration (exact data) and its refits may step up by it.
    coarse = [sd for sd in result.sd_history if sd > 1e-4]
    assert all(b <= a * (1 + 1e-9) for a, b in zip(coarse, coarse[1:]))
    assert result.problem.integrator.rtol < 1e-6 and "refitted at rtol" in " ".join(result.notes)
    assert result.parameters["M"].fixed and result.parameters["M"].value == 0.0


@pytest.mark.parametrize("seed", [0, 1])
def test_tricyclic_density_from_twenty_percent_off(flight, seed):
    guess = offset_guess({**TRUTH, **TRICYCLIC_IC}, 0.2, flight="case3", seed=seed)
    result = ff.fit("tricyclic-density", flight, guess=guess)
    assert result.converged, result.message
    for name, value in TRUTH.items():
        assert result.parameters[name].value == pytest.approx(value, rel=RECOVERY), name
    assert result.sd <= 0.002


def test_constant_density_fit_is_an_average(constant_density_fit, density_fit):
    """`tricyclic` (constant density) on the same data: the static moment is close to
    the truth at the mean density (within 10%), the damping badly off (more than 30%),
    and the fit leaves a large sd where Eq. 10 fits exactly."""
    result = constant_density_fit
    assert result.converged, result.message
    static, damping = TRUTH["B2"] * MEAN_DENSITY, TRUTH["B1"] * MEAN_DENSITY
    assert result.parameters["A2"].value == pytest.approx(static, rel=0.10)
    assert abs(result.parameters["A1"].value / damping - 1) > 0.30
    assert result.parameters["p"].value == pytest.approx(TRUTH["p"], rel=0.10)
    assert result.sd > 100 * max(density_fit.sd, 1e-6)
    assert result.sd > 0.1


# -- bad input ---------------------------------------------------------------------------------


def _without(column):
    return lambda f: ff.Flight(f.name, f.x, {k: v for k, v in f.columns.items() if k != column})


def _density_where(keep):
    def change(f):
        rho = np.where(keep(f.x), f.columns["density"], np.nan)
        return f.with_columns(density=rho)
    return change


def _density_times(factor_at):
    return lambda f: f.with_columns(density=f.columns["density"] * factor_at(f.x))


BAD_INPUTS = {
    "no density column": ("tricyclic-density", _without("density"), r"needs the known profile 'density'.*lacks"),
    "no Ix_Iy column": ("tricyclic-density", _without("Ix_Iy"), r"needs the known constant 'Ix_Iy'.*lacks"),
    "tricyclic without Ix_Iy": ("tricyclic", _without("Ix_Iy"), r"needs the known constant 'Ix_Iy'"),
    "rolling-trim without Ix_Iy": ("rolling-trim", lambda f: ff.Flight(
        f.name, f.x, {"theta": f.columns["alpha"], "psi": f.columns["beta"]}), r"'Ix_Iy'"),
    "Ix_Iy never given": ("tricyclic-density", lambda f: f.with_columns(Ix_Iy=np.full(f.n_stations, np.nan)),
                          r"'Ix_Iy'.*not given"),
    "density ends early": ("tricyclic-density", _density_where(lambda x: x <= 150.0),
                           r"profile 'density' covers x = 0\.\.150 but the stations span 0\.\.200"),
    "density starts late": ("tricyclic-density", _density_where(lambda x: x >= 20.0),
                            r"profile 'density' covers x = 20\.\.200"),
    "density zero": ("tricyclic-density", _density_times(lambda x: np.where(x == 100.0, 0.0, 1.0)),
                     r"'density' must be positive"),
    "density negative": ("tricyclic-density", _density_times(lambda x: np.where(x > 190.0, -1.0, 1.0)),
                         r"'density' must be positive"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_known_inputs_are_refused_naming_the_column(flight, case):
    model, change, message = BAD_INPUTS[case]
    with pytest.raises(ff.DataError, match=message) as error:
        ff.fit(model, change(flight))
    assert "case3" in str(error.value)  # names the flight
    assert "\n" not in str(error.value)
