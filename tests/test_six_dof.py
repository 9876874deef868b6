"""`six-dof` and `point-mass` against an independent integration (`six_dof_reference`:
SciPy, time as the variable, a quaternion and Euler's equations), closed forms and
linear theory; forward-mode sensitivities against finite differences of the
independent integration."""

from __future__ import annotations

import numpy as np
import pytest

import freeflight as ff
import six_dof_reference as ref
from freeflight.models import six_dof

TIGHT = ff.Integrator(rtol=1e-11, atol=1e-11, max_steps=16384)
SHELL = dict(six_dof.SHELL)
TRUTH = dict(six_dof.TRUTH)
#: A fin-stabilised body rolling slowly: restoring moment, no gyroscopic stiffness.
FINNED = {"mass": 2.0, "Ix": 4.0e-4, "Iy": 2.0e-2, "diameter": 0.05, "rho": 1.1, "sound_speed": 330.0}
FINNED_TRUTH = {**TRUTH, "CX0": 0.45, "CNa": 9.0, "Cma": -15.0, "Cmq": -120.0, "CYpa": 0.0, "Cnpa": 0.0,
                "Clp": -5.0, "u0": 600.0, "p0": 60.0, "theta0": 4.0, "psi0": 2.0, "dtheta0": -0.2, "dpsi0": 0.3}
CASES = [
    pytest.param(TRUTH, SHELL, np.linspace(0.0, 150.0, 26), id="spin-stabilised"),
    pytest.param({**TRUTH, "theta0": 12.0, "dpsi0": 1.0}, SHELL, np.linspace(3.0, 150.0, 26), id="large-yaw"),
    pytest.param(FINNED_TRUTH, FINNED, np.linspace(0.0, 200.0, 21), id="fin-stabilised"),
]
CHANNELS = ("t", "y", "z", "theta", "psi")
#: Agreement at tight tolerances: well inside a spark range's noise (1 us, 0.5 mm, 0.1 deg).
ATOL = {"t": 1e-10, "y": 1e-8, "z": 1e-8, "theta": 1e-7, "psi": 1e-7}


@pytest.mark.parametrize("values, constants, x", CASES)
def test_six_dof_matches_independent_integration(values, constants, x):
    ours = ff.simulate("six-dof", values, x, constants=constants, integrator=TIGHT)
    theirs = ref.six_dof(values, constants, x)
    for channel in CHANNELS:
        np.testing.assert_allclose(ours[channel], theirs[channel], rtol=0, atol=ATOL[channel], err_msg=channel)


def wrapped(degrees):
    """Angles in degrees brought into [-180, 180)."""
    return (np.asarray(degrees) + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("values, constants, x", CASES)
def test_six_dof_roll_matches_the_quaternion_of_the_independent_integration(values, constants, x):
    """`six-dof-roll` integrates ``phi' = p + psi' sin(theta)``; the reference rolls a
    quaternion with Euler's equations and reads the roll of its rotation matrix. The
    spin-stabilised shell turns ~300 times over the range."""
    values = {**values, "phi0": 25.0}
    ours = ff.simulate("six-dof-roll", values, x, constants=constants, integrator=TIGHT)
    theirs = ref.six_dof(values, constants, x)
    np.testing.assert_allclose(wrapped(ours["phi"] - theirs["phi"]), 0.0, atol=1e-6)
    for channel in CHANNELS:  # and the rest is six-dof's
        np.testing.assert_allclose(ours[channel], theirs[channel], rtol=0, atol=ATOL[channel], err_msg=channel)


def test_six_dof_at_the_default_integrator_is_inside_range_noise():
    """The default tolerances (1e-6) integrate a 150 m flight to a tenth of a spark
    range's noise or better."""
    x = np.linspace(0.0, 150.0, 26)
    ours = ff.simulate("six-dof", TRUTH, x, constants=SHELL)
    theirs = ref.six_dof(TRUTH, SHELL, x)
    noise = {"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1}
    for channel in CHANNELS:
        assert np.abs(ours[channel] - theirs[channel]).max() < 0.1 * noise[channel], channel


def test_point_mass_matches_independent_integration_and_six_dof_at_zero_yaw():
    values = {"CX0": 0.3, "t0": 0.002, "y0": 0.001, "z0": -0.002, "u0": 920.0, "v0": 0.5, "w0": -0.3}
    x = np.linspace(0.0, 300.0, 31)
    ours = ff.simulate("point-mass", values, x, constants={k: SHELL[k] for k in ("mass", "diameter", "rho",
                                                                              "sound_speed")}, integrator=TIGHT)
    theirs = ref.point_mass(values, SHELL, x)
    for channel in ("t", "y", "z"):
        np.testing.assert_allclose(ours[channel], theirs[channel], rtol=0, atol=ATOL[channel], err_msg=channel)
    # Without gravity, six-dof with the axis along the velocity and no spin stays at zero
    # yaw (statically stable: Cma < 0): the same path as the point mass (with gravity the axis lags the turning path
    # by microradians, and lift and the axial force's tilt move z by ~0.5 mm in 300 m).
    still = {**values, "g": 0.0}
    point = ff.simulate("point-mass", still, x, constants={k: SHELL[k] for k in ("mass", "diameter", "rho",
                                                                              "sound_speed")}, integrator=TIGHT)
    speed = np.sqrt(920.0**2 + 0.5**2 + 0.3**2)
    aligned = {**TRUTH, **still, "Cma": -2.0, "theta0": np.degrees(np.arcsin(0.3 / speed)),
               "psi0": np.degrees(np.arctan2(0.5, 920.0)), "dtheta0": 0.0, "dpsi0": 0.0, "p0": 0.0}
    rigid = ff.simulate("six-dof", aligned, x, constants=SHELL, integrator=TIGHT)
    for channel in ("t", "y", "z"):
        np.testing.assert_allclose(rigid[channel], point[channel], rtol=0, atol=ATOL[channel], err_msg=channel)


def test_drag_only_time_of_flight_is_the_closed_form():
    """No gravity, no yaw: u = u0 exp(-k x), t = t0 + (exp(k x) - 1) / (k u0), k = rho S CX0 / (2 m)."""
    values = {"CX0": 0.3, "t0": 0.0, "y0": 0.0, "z0": 0.0, "u0": 900.0, "v0": 0.0, "w0": 0.0, "g": 0.0}
    x = np.linspace(0.0, 500.0, 11)
    constants = {"mass": 0.1, "diameter": 0.02, "rho": 1.2, "sound_speed": 340.0}
    out = ff.simulate("point-mass", values, x, constants=constants, integrator=TIGHT)
    k = 1.2 * np.pi * 0.02**2 / 4 * 0.3 / (2 * 0.1)
    np.testing.assert_allclose(out["u"], 900.0 * np.exp(-k * x), rtol=1e-10)
    np.testing.assert_allclose(out["t"], (np.exp(k * x) - 1) / (k * 900.0), rtol=1e-10, atol=1e-14)


def test_small_yaw_arms_turn_at_the_frequencies_of_linear_theory():
    """Linear theory (McCoy ch. 10, per unit distance): the fast and slow arms turn at
    ``(P +- sqrt(P^2 - 4 M)) / 2``, ``P = Ix p / (Iy V)``, ``M = rho S d Cma / (2 Iy)``.
    Measured here from the simulated motion (small yaw, drag and damping off so that
    P and M stay constant) by a matrix pencil of psi + i theta."""
    from freeflight._start import matrix_pencil

    values = {**TRUTH, "CX0": 0.0, "CX2": 0.0, "Cmq": 0.0, "CYpa": 0.0, "Cnpa": 0.0, "Clp": 0.0, "CNa": 0.0,
              "g": 0.0, "v0": 0.0, "w0": 0.0, "theta0": 0.5, "psi0": 0.0, "dtheta0": 0.02, "dpsi0": 0.01}
    x = np.linspace(0.0, 60.0, 241)
    out = ff.simulate("six-dof", values, x, constants=SHELL, integrator=TIGHT)
    xi = out["psi"] + 1j * out["theta"]
    turning = np.sort(np.abs(matrix_pencil(x, xi, 2).imag))  # no lift, no gravity: the path stays put
    area = np.pi * SHELL["diameter"] ** 2 / 4
    P = SHELL["Ix"] * values["p0"] / (SHELL["Iy"] * values["u0"])
    M = SHELL["rho"] * area * SHELL["diameter"] * values["Cma"] / (2 * SHELL["Iy"])
    slow, fast = (P - np.sqrt(P**2 - 4 * M)) / 2, (P + np.sqrt(P**2 - 4 * M)) / 2
    np.testing.assert_allclose(turning, [slow, fast], rtol=2e-3)


#: One unknown of each kind: force, moment, Magnus moment, spin damping, initial velocity,
#: angle, rate and spin (each costs two independent integrations of the rolling body).
SENSITIVE = ("CNa", "Cma", "Cnpa", "Clp", "u0", "theta0", "dpsi0", "p0")


def test_six_dof_sensitivities_match_finite_differences_of_the_independent_integration():
    x = np.linspace(0.0, 80.0, 11)
    _, partials = ff.jacobian("six-dof", TRUTH, x, constants=SHELL, integrator=TIGHT)
    for name in SENSITIVE:
        step = 1e-5 * max(abs(TRUTH[name]), 1e-2)
        up = ref.six_dof({**TRUTH, name: TRUTH[name] + step}, SHELL, x, rtol=1e-11, atol=1e-12)
        down = ref.six_dof({**TRUTH, name: TRUTH[name] - step}, SHELL, x, rtol=1e-11, atol=1e-12)
        for channel in CHANNELS:
            difference = (up[channel] - down[channel]) / (2 * step)
            scale = np.abs(difference).max()
            if scale == 0:
                continue
            error = np.abs(partials[channel][name] - difference).max() / scale
            assert error < 1e-4, f"d{channel}/d{name}: relative error {error:.1e}"


def test_roll_sensitivities_match_finite_differences_of_the_independent_integration():
    """d phi / d (spin, its damping, pitch, initial roll) of `six-dof-roll` against
    central differences of the reference's quaternion roll."""
    values = {**TRUTH, "phi0": 25.0}
    x = np.linspace(0.0, 80.0, 11)
    _, partials = ff.jacobian("six-dof-roll", values, x, constants=SHELL, integrator=TIGHT)
    for name in ("p0", "Clp", "theta0", "phi0"):
        step = 1e-5 * max(abs(values[name]), 1e-2)
        up = ref.six_dof({**values, name: values[name] + step}, SHELL, x, rtol=1e-11, atol=1e-12)
        down = ref.six_dof({**values, name: values[name] - step}, SHELL, x, rtol=1e-11, atol=1e-12)
        difference = wrapped(up["phi"] - down["phi"]) / (2 * step)
        error = np.abs(partials["phi"][name] - difference).max() / np.abs(difference).max()
        assert error < 1e-4, f"dphi/d{name}: relative error {error:.1e}"


def test_small_yaw_swerve_follows_linear_theory():
    """Linear theory of the swerve (McCoy ch. 10): at small yaw the normal force turns
    the path toward the nose, ``y'' = k_N (psi - chi)``, ``z'' = -k_N (theta - gamma)``,
    ``k_N = rho S CNa / (2 m)``, chi and gamma the path's yaw and pitch. Checked on the
    simulated motion (no gravity, no drag or Magnus force), the accelerations by
    differences of a fine grid."""
    values = {**TRUTH, "CX0": 0.0, "CX2": 0.0, "CYpa": 0.0, "g": 0.0, "theta0": 1.0, "psi0": -0.5,
              "dtheta0": 0.05, "dpsi0": 0.03}
    x = np.linspace(0.0, 60.0, 6001)
    out = ff.simulate("six-dof", values, x, constants=SHELL, integrator=TIGHT)
    k_n = SHELL["rho"] * np.pi * SHELL["diameter"] ** 2 / 4 * values["CNa"] / (2 * SHELL["mass"])
    chi, gamma = np.arctan2(out["v"], out["u"]), -np.arctan2(out["w"], out["u"])
    inner = slice(50, -50)
    for position, angle, path, sign in (("y", "psi", chi, 1.0), ("z", "theta", gamma, -1.0)):
        acceleration = np.gradient(np.gradient(out[position], x), x)[inner]
        predicted = sign * k_n * (np.radians(out[angle]) - path)[inner]
        error = np.abs(acceleration - predicted).max() / np.abs(predicted).max()
        assert error < 0.02, (position, error)
