"""Five-shot spark-range programmes fitted with `six-dof` at the noise of spark ranges
(time 1 us, position 0.5 mm, angles 0.1 deg; 50 stations over 150 m), from the data
alone; Mach laws across shots launched at different speeds.

The issue's measures (CX0 within 0.5%, Cma within 1%, Cmq + Cm_alpha-dot within 10%;
every coefficient within its standard-error bands) are measured over 40 seeds by
benchmarks/range_programme.py (numbers in the README); here three seeds, each checked
against the same bounds."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import freeflight as ff
from freeflight.models import point_mass, six_dof

NOISE = {"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1, "phi": 1.0}
COEFFICIENTS = ("CX0", "CX2", "CNa", "Cma", "Cmq", "CYpa", "Cnpa", "Clp")


#: The gun of the programmes: calibers per turn of the rifling (the spin follows the speed).
TWIST = 2 * np.pi * 920.0 / (12000.0 * six_dof.SHELL["diameter"])


def programme(seed, shots=5, values=six_dof.TRUTH, speeds=None, model="six-dof", stations=50, length=150.0):
    """Shots of one projectile: launch speeds, angles, rates and spins scattered as a
    gun scatters them (the spin follows the speed: one twist); with a roll, the
    pins' roll at the muzzle anywhere."""
    rng = np.random.default_rng(1000 + seed)
    roll = np.random.default_rng(2000 + seed).uniform(-180, 180, shots)  # apart: the other draws as before
    per = []
    for k in range(shots):
        u0 = (speeds[k] if speeds is not None else 920.0) + rng.uniform(-20, 20)
        per.append({"u0": u0, "theta0": rng.uniform(-3, 3), "psi0": rng.uniform(-3, 3),
                    "dtheta0": rng.uniform(-0.15, 0.15), "dpsi0": rng.uniform(-0.15, 0.15),
                    "p0": 12000.0 * u0 / 920.0 + rng.uniform(-300, 300), "v0": rng.uniform(-1, 1),
                    "w0": rng.uniform(-1, 1), "t0": rng.uniform(0, 2e-3), "y0": rng.uniform(-5e-3, 5e-3),
                    "z0": rng.uniform(-5e-3, 5e-3), "phi0": roll[k]})
    model = ff.models.get(model)
    per = [{k: v for k, v in shot.items() if k in model.parameters} for shot in per]
    return ff.synthesize(model, values, stations=stations, length=length, first=2.0, flights=shots,
                         constants={k: six_dof.SHELL[k] for k in model.constants}, noise=_noise(model), seed=seed,
                         per_flight=per)


def _noise(model):
    return {c: NOISE[c] for c in ff.models.get(model).channel_names}


def _fit(model, flights):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return ff.fit(model, flights, noise=_noise(model))


@pytest.fixture(scope="module")
def fitted():
    return _fit("six-dof", programme(0))


def check_recovered(result):
    """The issue's bounds: CX0 within 0.5%, Cma within 1%, Cmq within 10%, every
    coefficient within 3.5 of its standard errors, the normalised sd near 1."""
    assert result.converged, result.message
    assert 0.85 < result.sd < 1.15  # normalised: the noise is known
    # stated sigmas in s, m and deg, met: no poor-fit warning (`policy.STATED_SHARE`)
    assert not [w for w in result.warnings if w.startswith("converged, but")], result.warnings
    value = {n: result.parameters[n].value for n in COEFFICIENTS}
    truth = six_dof.TRUTH
    assert abs(value["CX0"] / truth["CX0"] - 1) < 0.005
    assert abs(value["Cma"] / truth["Cma"] - 1) < 0.01
    assert abs(value["Cmq"] / truth["Cmq"] - 1) < 0.10
    for name in COEFFICIENTS:
        z = (value[name] - truth[name]) / result.parameters[name].stderr
        assert abs(z) < 3.5, (name, value[name], truth[name], z)


@pytest.mark.parametrize("seed", [0, 7, 23])
def test_five_shot_programme_recovers_the_coefficients(seed, fitted):
    check_recovered(fitted if seed == 0 else _fit("six-dof", programme(seed)))


def test_aliased_stations_with_the_guns_twist():
    """25 stations over 200 m: 8.3 m apart against the fast arm's 9.1 m wavelength, so
    the stations show the arm at an alias. The rifling's twist (a column) picks the
    alias pair that agrees with its spin (before: Cma off by more than its size)."""
    flights = ff.Flights([f.with_columns(twist=TWIST) for f in programme(1, shots=3, stations=25, length=200.0)])
    check_recovered(_fit("six-dof", flights))


def test_aliased_stations_without_the_twist_are_judged_by_full_fits():
    """Without the twist, the aliases that fit the swerve better than the pencil's
    pair are each fitted in full; the best fit wins (seed 1 chose a wrong alias by
    the start's residual alone: Cma -221%); the choice is said."""
    with pytest.warns(UserWarning, match=r"fast arm .* fewer than two times a cycle: the start chose among \d aliases"):
        result = _fit("six-dof", programme(1, shots=3, stations=25, length=200.0))
    check_recovered(result)


def test_roll_programme_measures_the_spin_and_its_damping():
    """`six-dof-roll`: painted-pin roll read modulo 360 deg to 1 deg. The start reads
    each shot's spin and the spin damping from the roll's phase law; the fit
    compares each roll with the integrated one (~300 turns on) shifted by whole
    turns to the nearest."""
    flights = programme(0, shots=3, model="six-dof-roll")
    assert np.all(np.abs(flights[0].columns["phi"]) <= 180.0)  # read modulo a turn
    result = _fit("six-dof-roll", flights)
    check_recovered(result)
    clp = result.parameters["Clp"]
    assert abs(clp.value / six_dof.TRUTH["Clp"] - 1) < 0.01 and clp.stderr < 0.005 * abs(clp.value)
    residual = np.concatenate([r["phi"] for r in result.residuals.values()])
    assert np.sqrt(np.nanmean(residual**2)) < 1.3  # the pins' noise, not whole turns


def test_drag_linear_in_mach_across_launch_speeds():
    """Shots at Mach 2.1 to 2.9 whose drag falls with Mach: the two-knot law recovers
    both knot values; the constant-drag model leaves the time residuals structured."""
    law = {"CX0": (2.2, 2.8)}
    model = point_mass.build(law)
    truth = {"CX0_1": 0.34, "CX0_2": 0.29, "t0": 0.0, "y0": 0.0, "z0": 0.0, "u0": 900.0, "v0": 0.0, "w0": 0.0}
    speeds = [714.0, 800.0, 880.0, 950.0, 986.0]  # Mach 2.1 .. 2.9 at 340 m/s
    flights = programme(3, values=truth, speeds=speeds, model=model)
    result = _fit(model, flights)
    assert result.converged, result.message
    for name in ("CX0_1", "CX0_2"):
        parameter = result.parameters[name]
        assert abs(parameter.value - truth[name]) < 3.5 * parameter.stderr, (name, parameter.value)
        assert abs(parameter.value / truth[name] - 1) < 0.01
    constant = _fit("point-mass", flights)
    assert constant.sd > 3 * result.sd  # one drag for all speeds does not fit the times
    # ... and says so against the stated sigmas (s and m), as the right law does not
    assert any(w.startswith("converged, but") and "stated sigmas" in w for w in constant.warnings), constant.warnings
    assert not [w for w in result.warnings if w.startswith("converged, but")], result.warnings
    # The report's curve: at the knots, the knot values and their standard errors.
    from freeflight._curves import mach_curves

    curve = mach_curves(result, mach=[2.2, 2.8])["CX0"]
    for k, name in enumerate(("CX0_1", "CX0_2")):
        assert curve.value[k] == pytest.approx(result.parameters[name].value, rel=1e-12)
        assert curve.stderr[k] == pytest.approx(result.parameters[name].stderr, rel=1e-9)
    flown = mach_curves(result)["CX0"].mach
    assert 1.5 < flown[0] < 734 / 340 and 2.8 < flown[-1] < 3.0  # from the slowest station to the fastest launch


def test_mach_law_models_name_their_knots():
    model = six_dof.build({"Cma": (2.0, 2.5, 3.0)})
    assert model.name == "six-dof[Cma(M 2/2.5/3)]"
    assert ("Cma_1", "Cma_2", "Cma_3") == tuple(c for c in model.coefficients if c.startswith("Cma"))
    assert model.units["Cma_2"] == "1/rad"
    with pytest.raises(ff.ModelError, match="needs two or more increasing Mach numbers"):
        six_dof.build({"Cma": (2.5,)})
    with pytest.raises(ff.ModelError, match="not a coefficient"):
        six_dof.build({"Cq": (2.0, 3.0)})


def test_coefficient_conversion_refuses_models_of_aerodynamic_coefficients(fitted):
    reference = ff.Reference(rho=1.2, S=np.pi * 0.02**2 / 4, d=0.02, Iy=6e-5)
    with pytest.raises(ff.ParameterError, match="fits the aerodynamic coefficients themselves"):
        fitted.coefficients(reference)


def test_the_report_draws_the_yaw_card(fitted, tmp_path):
    """theta against psi for a model that measures them among other channels."""
    from freeflight import _report

    assert _report.crossplot_channels(fitted.model) == ("theta", "psi")
    assert _report.crossplot_channels(ff.models.get("point-mass")) is None
    figure = _report.figure_crossplot(fitted, fitted.flights.names[0])
    axes = figure.axes[0]
    assert axes.get_xlabel() == "psi (deg)" and axes.get_ylabel() == "theta (deg)"


def test_roll_at_sparse_stations_is_said_to_be_aliased():
    """8.3 m between stations: the shell turns ~17 times between them, and spins 5.9%
    apart read the same roll, while the start knows the spin to 5%: the start says so."""
    flights = ff.Flights([f.with_columns(twist=TWIST)
                          for f in programme(1, shots=2, model="six-dof-roll", stations=25, length=200.0)])
    model = ff.models.get("six-dof-roll")
    with pytest.warns(UserWarning, match=r"spins 5.9% apart read the same roll there"):
        model.start(model, flights, {})
