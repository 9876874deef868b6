"""``tricyclic``: linear aerodynamics of a rolling body with trim (Eq. 9).

Chapman & Kirk (1970), Eq. 9, primes d/dx, constant roll rate ``p`` (rad per unit
distance)::

    alpha'' + A1 alpha' + A2 alpha - A3 sin(p x) + A4 cos(p x) + (Ix/Iy) p beta'  = 0
    beta''  + A1 beta'  + A2 beta  + A3 cos(p x) + A4 sin(p x) - (Ix/Iy) p alpha' = 0

``alpha`` (angle of attack) and ``beta`` (sideslip) in degrees. A1 (1/L) is the damping
(related to Cmq + Cmalpha-dot), A2 (1/L^2) the static moment (related to Cmalpha), A3,
A4 (deg/L^2) the trim moment, fixed in the rolling body. ``Ix_Iy`` is a known
per-flight constant.

Optional standard linear-theory term, held at zero unless freed: a Magnus moment
``M`` (1/L, per rad/L of spin), which adds ``M p beta`` to the alpha equation and
``-M p alpha`` to the beta equation. In the complex angle xi = beta + i alpha this
is a moment ``-i M p xi`` proportional to spin times angle and normal to the plane
of the angle of attack, the sense of the gyroscopic term.

Starting values: the complex angle xi = beta + i alpha of Eq. 9 obeys ``xi'' + (A1 +
i P) xi' + A2 xi = -(A3 + i A4) exp(-i p x)`` with P = (Ix/Iy) p: a sum of two damped
rotating modes and a trim mode at -p. A matrix pencil on the resampled data finds the
three exponents; A1, A2, p, A3, A4 and the initial conditions follow in closed form.
"""

from __future__ import annotations

import jax.numpy as jnp

import numpy as np

from .._model import Example, Model
from .._start import matrix_pencil, mode_amplitudes


def tricyclic_terms(x, state, coef, inputs, aero_scale=1.0):
    """Eq. 9 (aero_scale = 1) or Eq. 10 (aero_scale = rho(x)): the state derivative."""
    alpha, dalpha, beta, dbeta = state["alpha"], state["dalpha"], state["beta"], state["dbeta"]
    p = coef["p"]
    damping, static, trim_s, trim_c = (coef[k] for k in _aero_names(coef))
    sin_px, cos_px = jnp.sin(p * x), jnp.cos(p * x)
    gyro = inputs["Ix_Iy"] * p
    magnus = coef.get("M", 0.0) * p
    aero_alpha = damping * dalpha + static * alpha - trim_s * sin_px + trim_c * cos_px + magnus * beta
    aero_beta = damping * dbeta + static * beta + trim_s * cos_px + trim_c * sin_px - magnus * alpha
    return {
        "alpha": dalpha,
        "dalpha": -aero_scale * aero_alpha - gyro * dbeta,
        "beta": dbeta,
        "dbeta": -aero_scale * aero_beta + gyro * dalpha,
    }


def _aero_names(coef):
    return ("A1", "A2", "A3", "A4") if "A1" in coef else ("B1", "B2", "B3", "B4")


def tricyclic(x, state, coef, inputs):
    """Eq. 9: the state (alpha, alpha', beta, beta') and its derivative."""
    return tricyclic_terms(x, state, coef, inputs)


def tricyclic_density_gradient(x, state, coef, inputs):
    """Eq. 9 with the aerodynamic terms (A1..A4, Magnus) scaled by 1 + g x: Eq. 10 with
    rho(x) = 1 + g x; the gyroscopic terms are inertial and unscaled."""
    return tricyclic_terms(x, state, coef, inputs, aero_scale=1.0 + coef["rho_gradient"] * x)


# -- starting values -----------------------------------------------------------------------


def tricyclic_start(model, flights, fixed, density=None):
    """Closed-form starting values for `tricyclic` from a matrix pencil of beta + i alpha.

    Coefficients come from the flight with the most stations and are shared; the
    initial conditions of every flight come from its own modal fit.
    """
    estimates = [_estimate(flight) for flight in flights]
    estimates = [e for e in estimates if e is not None]
    if not estimates:
        return {}
    best = max(estimates, key=lambda e: e["stations"])
    start = {k: best[k] for k in ("p", "A1", "A2", "A3", "A4")}
    for e in estimates:
        start.update({f"{s}0[{e['flight']}]": e[s] for s in ("alpha", "dalpha", "beta", "dbeta")})
    return start


def _estimate(flight):
    """`_tricyclic_flight`, or None where its numbers fail (absurd data): one flight's
    failure leaves the others' estimates."""
    try:
        return _tricyclic_flight(flight)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return None


def _tricyclic_flight(flight):
    if not {"alpha", "beta", "Ix_Iy"} <= set(flight.columns):
        return None
    given = np.isfinite(flight.columns["alpha"]) & np.isfinite(flight.columns["beta"])
    x = flight.x[given]
    if len(x) < 8:
        return None
    xi = flight.columns["beta"][given] + 1j * flight.columns["alpha"][given]
    uniform = np.linspace(x[0], x[-1], 2 * len(x))
    resampled = np.interp(uniform, x, xi.real) + 1j * np.interp(uniform, x, xi.imag)
    exponents = matrix_pencil(uniform - x[0], resampled, 3)
    ix_iy = flight.constant("Ix_Iy")
    # Which exponent is the trim mode (undamped, at -p, consistent with P = Ix_Iy p)?
    def mismatch(k):
        pair = [exponents[j] for j in range(3) if j != k]
        return abs(exponents[k].real) + abs(-sum(pair).imag - ix_iy * -exponents[k].imag)
    trim = min(range(3), key=mismatch)
    pair = np.array([exponents[j] for j in range(3) if j != trim])
    p = -exponents[trim].imag
    a1 = -float(pair.sum().real)
    a2 = float((pair[0] * pair[1]).real)
    exponents = np.array([pair[0], pair[1], -1j * p])
    amplitudes = mode_amplitudes(x, xi, exponents)
    k = amplitudes[2]
    trim_moment = -k * (a2 - p**2 + p * ix_iy * p - 1j * p * a1)
    xi0 = amplitudes.sum()
    dxi0 = (amplitudes * exponents).sum()
    if not all(np.isfinite([p, a1, a2, xi0, dxi0])):
        return None
    return {
        "flight": flight.name, "stations": len(x), "p": float(p), "A1": a1, "A2": a2,
        "A3": float(trim_moment.real), "A4": float(trim_moment.imag),
        "alpha": float(xi0.imag), "dalpha": float(dxi0.imag), "beta": float(xi0.real), "dbeta": float(dxi0.real),
    }



MODEL = Model(
    name="tricyclic",
    states=("alpha", "dalpha", "beta", "dbeta"),
    coefficients=("p", "A1", "A2", "A3", "A4", "M"),
    vector_field=tricyclic,
    channels={"alpha": "alpha", "beta": "beta"},
    constants=("Ix_Iy",),
    held={"M": 0.0},
    roles={"p": "roll-rate", "A1": "damping", "A2": "static", "A3": "trim", "A4": "trim", "M": "magnus"},
    start=tricyclic_start,
    density_variant=tricyclic_density_gradient,
    # Case 1 of the paper: linear aerodynamics, constant roll, a body-fixed trim.
    example=Example({"p": 0.05, "A1": 0.004, "A2": 0.01, "A3": 0.002, "A4": -0.001, "alpha0": 5.0, "dalpha0": 0.1,
                     "beta0": -3.0, "dbeta0": 0.2}, stations=30, length=200.0, constants={"Ix_Iy": 0.6},
                    noise=0.1),
    units={
        "p": "rad/L",
        "A1": "1/L",
        "A2": "1/L^2",
        "A3": "deg/L^2",
        "A4": "deg/L^2",
        "M": "1/(L rad)",
        "alpha0": "deg",
        "dalpha0": "deg/L",
        "beta0": "deg",
        "dbeta0": "deg/L",
    },
    description=(
        "Linear aerodynamics of a body rolling at constant rate p with a body-fixed trim, "
        "Chapman & Kirk Eq. 9; optional Magnus moment M held at zero."
    ),
)
