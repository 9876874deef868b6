"""``point-mass``: a point-mass (three degrees of freedom) trajectory for drag-only
reductions: time of arrival and position, e.g. of Doppler- or altimeter-tracked flights.

Frame, units and Mach laws as `six-dof` (`freeflight.models._range`: X = x down
range, Y right, Z down, SI). With ``V = (u, v, w)``, ``q S = rho |V|^2 / 2 * pi d^2 /
4`` and the drag coefficient ``CX0`` (at zero yaw the axial force of `six-dof` is
the drag, so the two models share the coefficient and its Mach laws)::

    m dV/dt = -q S CX0(M) V / |V| + m (0, 0, g)
    dt/dx = 1/u,   dy/dx = v/u,   dz/dx = w/u

Channels ``t`` (s), ``y``, ``z`` (m); unknowns per shot their initial values ``t0``,
``y0``, ``z0`` and the velocity ``u0``, ``v0``, ``w0`` (m/s). Known constants per shot:
``mass`` (kg), ``diameter`` (m), ``rho`` (kg/m^3), ``sound_speed`` (m/s).
"""

from __future__ import annotations

import numpy as np

from .._model import Example, Model, scaled_coefficients
from . import _range

COEFFICIENTS = ("CX0", "g")
STATES = ("t", "y", "z", "u", "v", "w")
CONSTANTS = ("mass", "diameter") + _range.AIR
CHANNELS = ("t", "y", "z")
UNITS = {"CX0": "1", "g": "m/s^2", "t0": "s", "y0": "m", "z0": "m", "u0": "m/s", "v0": "m/s", "w0": "m/s"}


def make_vector_field(laws):
    """The equations above, ``CX0`` read at the local Mach number where `laws` say so."""

    def point_mass(x, state, coef, inputs):
        u, v, w = state["u"], state["v"], state["w"]
        speed = (u * u + v * v + w * w) ** 0.5
        drag = _range.coefficient(coef, "CX0", speed / inputs["sound_speed"], laws)
        per_mass = 0.5 * inputs["rho"] * speed * _range.reference_area(inputs["diameter"]) * drag / inputs["mass"]
        return {"t": 1.0 / u, "y": v / u, "z": w / u, "u": -per_mass, "v": -per_mass * v / u,
                "w": (-per_mass * w + coef["g"]) / u}

    return point_mass


def point_mass_start(model, flights, fixed):
    """Per shot: ``t0``, ``u0`` and the drag from a quadratic fit of the time of arrival
    (`_range.time_of_flight_start`); ``y0, v0`` and ``z0, w0`` from straight lines
    through the positions (gravity's drop ``g x^2 / (2 u0^2)`` removed). The drag is
    the median over the shots (a Mach law starts flat at it)."""
    start, drags = {}, []
    for flight in flights:
        try:
            found = _shot(flight)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError, KeyError):
            found = None
        if found is None:
            continue
        drags.append(found.pop("CX0"))
        start.update({f"{n}[{flight.name}]": v for n, v in found.items() if np.isfinite(v)})
    if drags:
        names = [c for c in model.coefficients if c == "CX0" or c.startswith("CX0_")]
        start.update({n: float(np.median(drags)) for n in names})
    return start


def _shot(flight):
    given = np.isfinite(flight.columns.get("t", np.full(len(flight.x), np.nan)))
    if given.sum() < 4:
        return None
    m, d, rho = (flight.constant(n) for n in ("mass", "diameter", "rho"))
    t0, u0, cx0 = _range.time_of_flight_start(flight.x[given], flight.columns["t"][given], m, d, rho)
    out = {"t0": t0, "u0": u0, "CX0": cx0}
    for channel, speed in (("y", "v0"), ("z", "w0")):
        values = flight.columns.get(channel)
        if values is None or np.isfinite(values).sum() < 2:
            continue
        ok = np.isfinite(values)
        x = flight.x[ok]
        drop = _range.G * x**2 / (2 * u0**2) if channel == "z" else 0.0
        slope, offset = np.polyfit(x, values[ok] - drop, 1)
        out[f"{channel}0"], out[speed] = float(offset), float(slope * u0)
    return out


def build(laws=None) -> Model:
    """`point-mass` with ``CX0`` varying with Mach number where `laws` say
    (``{"CX0": Mach knots}``: its values at the knots, ``CX0_1``, ``CX0_2``, ...,
    piecewise linear between them). ``build()`` is the catalog model."""
    laws = _range.check_laws(laws, COEFFICIENTS[:1], "point-mass")
    coefficients = _range.expand(COEFFICIENTS, laws)
    drag = tuple(c for c in coefficients if c != "g")
    field = make_vector_field(laws)
    return Model(
        name=_range.law_name("point-mass", laws),
        states=STATES,
        coefficients=coefficients,
        vector_field=field,
        channels={c: c for c in CHANNELS},
        constants=CONSTANTS,
        optional=CHANNELS,
        check_data=_range.check_data,
        held={"g": _range.G},
        roles={drag[0]: "drag"},
        start=point_mass_start,
        density_variant=scaled_coefficients(field, drag),
        units=_range.law_units(UNITS, laws),
        length_unit="m",
        mach_laws=_range.mach_laws_of(laws),
        mach_variant=lambda coefficient, reference: build({**laws, coefficient: _range.MachSlope(reference)}),
        description=("Point-mass (3-DOF) trajectory with drag, x down range, SI units: time of arrival and "
                     "position for drag-only reductions." + _range.law_description(laws)),
        example=Example({"CX0": 0.30, "t0": 0.002, "y0": 0.001, "z0": -0.002, "u0": 920.0, "v0": 0.5, "w0": -0.3},
                        stations=40, length=200.0, first=2.0,
                        constants={"mass": 0.10, "diameter": 0.02, "rho": 1.2, "sound_speed": 340.0},
                        noise={"t": 1e-6, "y": 5e-4, "z": 5e-4}),
    )


MODEL = build()
