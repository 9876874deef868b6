"""``tricyclic-density``: linear aerodynamics of a rolling body through varying density (Eq. 10).

Chapman & Kirk (1970), Eq. 10: Eq. 9 with every aerodynamic term multiplied by a known
density ratio rho(x) along the path, primes d/dx, constant roll rate ``p`` (rad/L)::

    alpha'' + rho(x) [B1 alpha' + B2 alpha - B3 sin(p x) + B4 cos(p x)] + (Ix/Iy) p beta'  = 0
    beta''  + rho(x) [B1 beta'  + B2 beta  + B3 cos(p x) + B4 sin(p x)] - (Ix/Iy) p alpha' = 0

``alpha``, ``beta`` in degrees. B1..B4 are the A1..A4 of `tricyclic` per unit density
ratio: where rho = 1 the two models coincide (B = A). ``density`` is a known profile, a
column of the data interpolated along x by the framework's cubic spline; it must be
positive and cover the stations. Its unit is the user's: a ratio to a reference
density (the conversion to aerodynamic coefficients takes that reference as
``Reference.rho``), or an absolute density (then pass ``rho=1`` in the column's unit).
The gyroscopic term is inertial and carries no density. ``Ix_Iy`` is a known
per-flight constant.

The optional Magnus moment ``M`` (held at zero unless freed) is aerodynamic, so it is
scaled by rho(x) too: ``rho M p beta`` in the alpha equation, ``-rho M p alpha`` in
the beta equation (see `tricyclic`).
"""

from __future__ import annotations

import numpy as np

from .._errors import DataError
from .._model import Example, Model
from .tricyclic import tricyclic_start, tricyclic_terms

_AERO = (("A1", "B1"), ("A2", "B2"), ("A3", "B3"), ("A4", "B4"))


def tricyclic_density(x, state, coef, inputs):
    """Eq. 10: the state (alpha, alpha', beta, beta') and its derivative."""
    return tricyclic_terms(x, state, coef, inputs, aero_scale=inputs["density"])


def mean_density(flight) -> float:
    """The path average of the flight's ``density`` over its stations (trapezoid rule
    on the profile's own knots), NaN when the flight has no usable profile."""
    try:
        x, rho = flight.profile("density")
    except DataError:  # no usable profile: the start falls back to the defaults
        return float("nan")
    inside = (x >= flight.x[0]) & (x <= flight.x[-1])
    x, rho = (x[inside], rho[inside]) if inside.sum() >= 2 else (x, rho)
    return float(np.sum(0.5 * (rho[1:] + rho[:-1]) * np.diff(x)) / (x[-1] - x[0]))


def tricyclic_density_start(model, flights, fixed):
    """Starting values: the constant-density `tricyclic` estimate (a matrix pencil of
    beta + i alpha) read as an average, B = A / (mean density over the stations).

    With the density falling along the path the average fit sees a stretched
    oscillation, so the start is rough (the damping most of all); the differential
    corrections do the rest.
    """
    fixed = dict(fixed or {})
    estimate = tricyclic_start(model, flights, {})
    densities = [mean_density(f) for f in flights]
    densities = [d for d in densities if np.isfinite(d) and d > 0]
    if not estimate or not densities:
        return {}
    average = float(np.mean(densities))
    start = {k: v for k, v in estimate.items() if k not in dict(_AERO)}
    start.update({b: estimate[a] / average for a, b in _AERO if a in estimate})
    return {k: v for k, v in start.items() if k not in fixed}


MODEL = Model(
    name="tricyclic-density",
    states=("alpha", "dalpha", "beta", "dbeta"),
    coefficients=("p", "B1", "B2", "B3", "B4", "M"),
    vector_field=tricyclic_density,
    channels={"alpha": "alpha", "beta": "beta"},
    constants=("Ix_Iy",),
    profiles=("density",),
    held={"M": 0.0},
    roles={"p": "roll-rate", "B1": "damping", "B2": "static", "B3": "trim", "B4": "trim", "M": "magnus"},
    start=tricyclic_density_start,
    # Case 3 of the paper: case 1's body through a density falling threefold.
    example=Example({"p": 0.05, "B1": 0.004, "B2": 0.01, "B3": 0.002, "B4": -0.001, "alpha0": 5.0,
                     "dalpha0": 0.1, "beta0": -3.0, "dbeta0": 0.2}, stations=40, length=200.0,
                    constants={"Ix_Iy": 0.6}, profiles={"density": (np.array([0.0, 200.0]),
                                                                    np.array([1.5, 0.5]))}, noise=0.1),
    units={
        "p": "rad/L",
        "B1": "1/L",
        "B2": "1/L^2",
        "B3": "deg/L^2",
        "B4": "deg/L^2",
        "M": "1/(L rad)",
        "alpha0": "deg",
        "dalpha0": "deg/L",
        "beta0": "deg",
        "dbeta0": "deg/L",
    },
    description=(
        "Linear aerodynamics of a body rolling at constant rate p with a body-fixed trim, "
        "every aerodynamic term scaled by a known density profile rho(x) (column 'density'), "
        "Chapman & Kirk Eq. 10; B1..B4 are tricyclic's A1..A4 per unit density; optional "
        "Magnus moment M held at zero."
    ),
)
