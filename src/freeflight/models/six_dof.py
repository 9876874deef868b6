"""``six-dof``: a rigid, axially symmetric projectile in six degrees of freedom, for
spark-range reductions (time of arrival, swerve and angular motion fitted together).

The formulation is McCoy's ("Modern Exterior Ballistics", ch. 9): the body axis as a
unit vector and the angular momentum as a vector, so no Euler angle is integrated
and nothing is singular. Frame and units: `freeflight.models._range` (X down range,
Y right, Z down; SI). The independent variable is the distance X = x down range;
every derivative below in time is divided by ``u = dX/dt``.

States: time ``t``; the centre of gravity's ``y``, ``z``; its velocity ``(u, v, w)``;
the body axis ``a = (ax, ay, az)`` (its length is conserved; ``e = a / |a|``); the
angular momentum over the transverse inertia, ``h = H / Iy = (Ix/Iy) p e + w_T``
(rad/s; ``p = (Iy/Ix) h.e`` the spin, ``w_T = h - (h.e) e`` the transverse angular
velocity).

With ``V = (u, v, w)`` (still air), ``|V|`` its speed, ``M = |V| / sound_speed``,
``q S = rho |V|^2 / 2 * pi d^2 / 4``, ``V_T = V - (V.e) e`` the cross flow and
``sin^2(alpha_t) = |V_T|^2 / |V|^2``::

    m dV/dt = q S [ -(CX0 + CX2 sin^2 alpha_t) e             axial force
                    - CNa V_T / |V|                           normal force
                    + CYpa (p d / |V|) (V x e) / |V| ]        Magnus force
              + m (0, 0, g)
    Iy dh/dt = q S d [ Cma (V x e) / |V|                      pitching moment
                       + Cmq (d / |V|) w_T                    damping (Cmq + Cm_alpha-dot)
                       + Cnpa (p d / |V|) V_T / |V|           Magnus moment
                       + Clp (p d / |V|) e ]                  spin damping
    da/dt = h x a,   dt/dx = 1/u,   dy/dx = v/u,   dz/dx = w/u

Sign conventions: ``Cma > 0`` overturns (spin-stabilised shells), ``< 0`` restores
(fin-stabilised); ``Cmq < 0`` and ``Clp < 0`` damp; with ``p > 0`` (right-handed
about the nose) and the nose above the velocity, ``CYpa > 0`` pushes to the right
(+Y) and ``Cnpa > 0`` turns the nose to the right. The normal force is ``CNa
sin(alpha_t)``, the axial force along the body axis.

Channels: ``t`` (s), ``y``, ``z`` (m), and the axis's pitch ``theta = asin(-e_Z)``
(nose up positive) and yaw ``psi = atan2(e_Y, e_X)`` (nose right positive), in
degrees. Any subset may be missing at a station.

Unknowns per shot (initial conditions at x = 0): ``t0``, ``y0``, ``z0``, ``u0``,
``v0``, ``w0`` (m/s), ``theta0``, ``psi0`` (deg), ``dtheta0``, ``dpsi0`` (deg/m, d/dx),
``p0`` (spin, rad/s). Known constants per shot (columns): ``mass`` (kg), ``Ix``,
``Iy`` (kg m^2), ``diameter`` (m), ``rho`` (kg/m^3), ``sound_speed`` (m/s). Gravity
``g`` is held at 9.80665 m/s^2.

Any coefficient may vary with Mach number (`build`'s ``laws``): a shot programme at
several launch speeds then fits the coefficient's values at knots in Mach.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._model import Example, Model, scaled_coefficients
from . import _range
from ._six_dof_start import six_dof_start

COEFFICIENTS = ("CX0", "CX2", "CNa", "Cma", "Cmq", "CYpa", "Cnpa", "Clp", "g")
STATES = ("t", "y", "z", "u", "v", "w", "ax", "ay", "az", "hx", "hy", "hz")
INITIAL = ("t0", "y0", "z0", "u0", "v0", "w0", "theta0", "psi0", "dtheta0", "dpsi0", "p0")
CONSTANTS = ("mass", "Ix", "Iy", "diameter") + _range.AIR
CHANNELS = ("t", "y", "z", "theta", "psi")

UNITS = {
    "CX0": "1", "CX2": "1", "CNa": "1/rad", "Cma": "1/rad", "Cmq": "1/rad", "CYpa": "1/rad^2",
    "Cnpa": "1/rad^2", "Clp": "1", "g": "m/s^2",
    "t0": "s", "y0": "m", "z0": "m", "u0": "m/s", "v0": "m/s", "w0": "m/s", "theta0": "deg", "psi0": "deg",
    "dtheta0": "deg/m", "dpsi0": "deg/m", "p0": "rad/s",
    "t": "s", "y": "m", "z": "m", "theta": "deg", "psi": "deg",
}

#: The coefficients are the aerodynamic coefficients themselves: roles of their own,
#: which the conversion of the angular models (static -> Cm_alpha, ...) leaves alone.
ROLES = {"CX0": "drag", "CX2": "yaw-drag", "CNa": "normal-force", "Cma": "pitching-moment",
         "Cmq": "pitch-damping", "CYpa": "magnus-force", "Cnpa": "magnus-moment", "Clp": "spin-damping"}

DEG = _range.DEG


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def make_vector_field(laws, roll=False):
    """The equations above with the coefficients of `laws` read at the local Mach
    number; with `roll`, also the roll angle ``phi`` (`roll_rate`)."""

    def six_dof(x, state, coef, inputs):
        m, ix, iy, d = inputs["mass"], inputs["Ix"], inputs["Iy"], inputs["diameter"]
        V = (state["u"], state["v"], state["w"])
        a = (state["ax"], state["ay"], state["az"])
        h = (state["hx"], state["hy"], state["hz"])
        speed = jnp.sqrt(_dot(V, V))
        norm = jnp.sqrt(_dot(a, a))
        e = tuple(c / norm for c in a)
        mach = speed / inputs["sound_speed"]
        C = {n: _range.coefficient(coef, n, mach, laws) for n in COEFFICIENTS[:-1]}
        qs = 0.5 * inputs["rho"] * speed**2 * _range.reference_area(d)
        along = _dot(V, e)
        cross_flow = tuple(V[i] - along * e[i] for i in range(3))
        h_axial = _dot(h, e)
        spin = iy / ix * h_axial
        w_t = tuple(h[i] - h_axial * e[i] for i in range(3))
        v_x_e = _cross(V, e)
        sin2 = _dot(cross_flow, cross_flow) / speed**2
        spin_ratio = spin * d / speed
        force = tuple(
            qs * (-(C["CX0"] + C["CX2"] * sin2) * e[i] - C["CNa"] * cross_flow[i] / speed
                  + C["CYpa"] * spin_ratio * v_x_e[i] / speed)
            for i in range(3))
        moment = tuple(
            qs * d * (C["Cma"] * v_x_e[i] / speed + C["Cmq"] * (d / speed) * w_t[i]
                      + C["Cnpa"] * spin_ratio * cross_flow[i] / speed + C["Clp"] * spin_ratio * e[i])
            for i in range(3))
        gravity = (0.0, 0.0, coef["g"])
        da = _cross(h, a)
        u = state["u"]
        out = {"t": 1.0 / u, "y": state["v"] / u, "z": state["w"] / u}
        for i, name in enumerate("uvw"):
            out[name] = (force[i] / m + gravity[i]) / u
        for i, name in enumerate(("ax", "ay", "az")):
            out[name] = da[i] / u
        for i, name in enumerate(("hx", "hy", "hz")):
            out[name] = moment[i] / iy / u
        if roll:
            out["phi"] = roll_rate(e, h, spin) / u
        return out

    return six_dof


def roll_rate(e, h, spin):
    """``d phi / dt = p + psi' sin(theta)``: the rate of the roll angle of the aerospace
    yaw-pitch-roll sequence (``p = phi' - psi' sin(theta)`` about the body axis), with
    ``psi' = (e_X e_Y' - e_Y e_X') / (e_X^2 + e_Y^2)``, ``e' = h x e`` and
    ``sin(theta) = -e_Z``."""
    de = _cross(h, e)
    psi_rate = (e[0] * de[1] - e[1] * de[0]) / (e[0] ** 2 + e[1] ** 2)
    return spin - psi_rate * e[2]


def axis(theta, psi):
    """The body axis of pitch `theta` and yaw `psi` (rad): ``(cos t cos p, cos t sin p, -sin t)``."""
    return (jnp.cos(theta) * jnp.cos(psi), jnp.cos(theta) * jnp.sin(psi), -jnp.sin(theta))


def initial_state(ic, coef, inputs):
    """The states at x = 0 from the unknowns: the axis from theta0, psi0; ``h`` from the
    spin and the axis's turning rate ``de/dt = u0 (e_theta theta' + e_psi psi')``,
    ``w_T = e x de/dt``."""
    theta, psi = ic["theta0"] * DEG, ic["psi0"] * DEG
    e = axis(theta, psi)
    e_theta = (-jnp.sin(theta) * jnp.cos(psi), -jnp.sin(theta) * jnp.sin(psi), -jnp.cos(theta))
    e_psi = (-jnp.cos(theta) * jnp.sin(psi), jnp.cos(theta) * jnp.cos(psi), 0.0 * theta)
    rate = tuple(ic["u0"] * (e_theta[i] * ic["dtheta0"] + e_psi[i] * ic["dpsi0"]) * DEG for i in range(3))
    w_t = _cross(e, rate)
    spin = inputs["Ix"] / inputs["Iy"] * ic["p0"]
    state = {"t": ic["t0"], "y": ic["y0"], "z": ic["z0"], "u": ic["u0"], "v": ic["v0"], "w": ic["w0"]}
    state.update({n: e[i] for i, n in enumerate(("ax", "ay", "az"))})
    state.update({n: spin * e[i] + w_t[i] for i, n in enumerate(("hx", "hy", "hz"))})
    if "phi0" in ic:
        state["phi"] = ic["phi0"] * DEG
    return state


def observe(x, state, coef, inputs):
    """Time, position, the axis's pitch and yaw (deg) and, with a roll state, the roll (deg)."""
    a = (state["ax"], state["ay"], state["az"])
    norm = jnp.sqrt(_dot(a, a))
    theta = jnp.arcsin(jnp.clip(-a[2] / norm, -1.0, 1.0))
    psi = jnp.arctan2(a[1], a[0])
    out = {"t": state["t"], "y": state["y"], "z": state["z"], "theta": theta / DEG, "psi": psi / DEG}
    if "phi" in state:
        out["phi"] = state["phi"] / DEG
    return out


def build(laws=None, roll: bool = False) -> Model:
    """`six-dof` with the coefficients of `laws` (``{coefficient: Mach knots}``)
    varying with Mach number, piecewise linearly between the knots (two knots:
    linear in Mach); the knot values ``CX0_1``, ``CX0_2``, ... replace the coefficient
    among the unknowns. With `roll`, `six-dof-roll`: also the roll angle ``phi``
    (deg, measured modulo 360: painted pins) as a state and a channel, and each
    shot's ``phi0`` among the unknowns. ``build()`` is the catalog model."""
    base = "six-dof-roll" if roll else "six-dof"
    laws = _range.check_laws(laws, COEFFICIENTS[:-1], base)
    coefficients = _range.expand(COEFFICIENTS, laws)
    roles = {}
    for name, role in ROLES.items():
        roles[_range.mach_law_names(name, laws[name])[0] if name in laws else name] = role
    field = make_vector_field(laws, roll)
    channels = CHANNELS + ("phi",) * roll
    return Model(
        name=_range.law_name(base, laws),
        states=STATES + ("phi",) * roll,
        coefficients=coefficients,
        vector_field=field,
        density_variant=scaled_coefficients(field, [c for c in coefficients if c != "g"]),
        channels=channels,
        observe=observe,
        constants=CONSTANTS,
        optional=channels,
        check_data=_range.check_data,
        held={"g": _range.G},
        roles=roles,
        start=six_dof_start,
        initial=initial_state,
        initial_names=INITIAL + ("phi0",) * roll,
        units=_range.law_units({**UNITS, "phi": "deg", "phi0": "deg"} if roll else UNITS, laws),
        length_unit="m",
        mach_laws=_range.mach_laws_of(laws),
        mach_variant=lambda coefficient, reference: build({**laws, coefficient: _range.MachSlope(reference)}, roll),
        periodic={"phi": 360.0} if roll else {},
        unbounded=("phi",) * roll,
        description=(
            "Rigid axially symmetric projectile in six degrees of freedom (McCoy's formulation: body axis and "
            "angular momentum vectors), x down range, SI units; time, swerve and pitch/yaw fitted together."
            + (" With the roll angle phi (painted pins, read modulo 360 deg) as a state and a channel." if roll
               else "")
            + _range.law_description(laws)
        ),
        example=ROLL_EXAMPLE if roll else EXAMPLE,
    )


#: A 20 mm-class spin-stabilised shell at Mach 2.7, 50 stations over 150 m, at the
#: noise of spark ranges (1 microsecond, 0.5 mm, 0.1 deg).
SHELL = {"mass": 0.10, "Ix": 4.0e-6, "Iy": 6.0e-5, "diameter": 0.02, "rho": 1.2, "sound_speed": 340.0}
TRUTH = {"CX0": 0.30, "CX2": 4.0, "CNa": 2.8, "Cma": 2.0, "Cmq": -12.0, "CYpa": -0.3, "Cnpa": 0.4, "Clp": -0.02,
         "t0": 0.001, "y0": 0.002, "z0": -0.001, "u0": 920.0, "v0": 0.6, "w0": -0.4, "theta0": 1.5, "psi0": -1.0,
         "dtheta0": 0.05, "dpsi0": 0.08, "p0": 12000.0}
EXAMPLE = Example(TRUTH, stations=50, length=150.0, first=2.0, constants=SHELL,
                  noise={"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1})
#: The same shell with its roll read from painted pins to 1 deg.
ROLL_EXAMPLE = Example({**TRUTH, "phi0": 30.0}, stations=50, length=150.0, first=2.0, constants=SHELL,
                       noise={"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1, "phi": 1.0})

MODEL = build()
