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

import math

import jax.numpy as jnp
import numpy as np

from .._model import Example, Model, scaled_coefficients
from .._interpolate import spline_coefficients
from .._start import matrix_pencil, mode_amplitudes
from . import _range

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

DEG = math.pi / 180.0


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def make_vector_field(laws):
    """The equations above with the coefficients of `laws` read at the local Mach number."""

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
        return out

    return six_dof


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
    return state


def observe(x, state, coef, inputs):
    """Time, position and the axis's pitch and yaw (deg)."""
    a = (state["ax"], state["ay"], state["az"])
    norm = jnp.sqrt(_dot(a, a))
    theta = jnp.arcsin(jnp.clip(-a[2] / norm, -1.0, 1.0))
    psi = jnp.arctan2(a[1], a[0])
    return {"t": state["t"], "y": state["y"], "z": state["z"], "theta": theta / DEG, "psi": psi / DEG}


# -- starting values -----------------------------------------------------------------------


def six_dof_start(model, flights, fixed):
    """Starting values from the data of each shot (no guess):

    - drag, ``t0`` and ``u0`` from a quadratic fit of the time of arrival
      (`_range.time_of_flight_start`);
    - the angular motion as two rotating modes of ``xi = psi + i theta`` (gravity's
      turn of the path removed): their exponents by a matrix pencil per shot, then
      the median over the shots (the exponents per unit distance depend on the spin
      per unit distance and the static moment, which a programme's shots share; the
      median passes over a shot whose motion is too small for its own pencil); each
      shot's initial angles and rates from a linear fit at those exponents. Linear
      theory's ``phi_f phi_s = M`` and ``phi_f + phi_s = -P`` give Cma and the spin,
      the sum of the damping rates the damping (Cmq, after the normal force's share);
    - the normal force from the swerve: ``y'' = k_N (psi - psi_path)``, ``z'' = g/u^2 -
      k_N (theta - theta_path)``, ``k_N = rho S CNa / (2 m)``, a linear fit of the
      positions against the twice-integrated angles;
    - ``y0``, ``z0``, ``v0``, ``w0`` from the same fits; CX2, CYpa, Cnpa and Clp start
      at 0 (small effects; the fit's first corrections find them).

    Shared coefficients are the medians over the shots; a Mach law starts flat at
    that value.
    """
    shots = [s for s in (_guarded(_timed, f) for f in flights) if s is not None]
    if not shots:
        return {}
    pencils = [s["modes"] for s in shots if s.get("modes") is not None]
    if pencils:
        modes = np.median(np.real(pencils), axis=0) + 1j * np.median(np.imag(pencils), axis=0)
        for shot in shots:
            if shot.get("angles") is not None:
                shot.update(_guarded(_angular, shot, modes) or {})
    for shot in shots:
        shot.update(_guarded(_swerve, shot) or {})
    start = {}
    for name in ("CX0", "CNa", "Cma", "Cmq"):
        values = [s[name] for s in shots if np.isfinite(s.get(name, np.nan))]
        if values:
            value = float(np.median(values))
            start.update({n: value for n in _names_of(model, name)})
    for name in ("CX2", "CYpa", "Cnpa", "Clp"):
        if not any(n in start for n in _names_of(model, name)):
            start.update({n: 0.0 for n in _names_of(model, name)})
    for s in shots:
        start.update({f"{n}[{s['flight']}]": s[n] for n in INITIAL if n in s and np.isfinite(s[n])})
    return start


def _names_of(model, name):
    """The unknowns of coefficient `name` in `model`: itself or its Mach-law knot values."""
    if name in model.coefficients:
        return (name,)
    return tuple(c for c in model.coefficients if c.startswith(name + "_") and c[len(name) + 1:].isdigit())


def _guarded(function, *args):
    """`function(*args)`, or None where the numbers of absurd data fail: one shot's
    failure leaves the others' estimates."""
    try:
        return function(*args)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, KeyError):
        return None


def _series(flight, channel):
    if channel not in flight.columns:
        return np.zeros(0), np.zeros(0)
    values = flight.columns[channel]
    given = np.isfinite(values)
    return flight.x[given], values[given]


def _timed(flight):
    """One shot's time-of-flight start and, where the angles allow, its own pencil's
    two modes (fast first)."""
    x_t, t = _series(flight, "t")
    if len(x_t) < 4:
        return None
    constants = {n: flight.constant(n) for n in ("mass", "Ix", "Iy", "diameter", "rho")}
    t0, u0, cx0 = _range.time_of_flight_start(x_t, t, constants["mass"], constants["diameter"], constants["rho"])
    shot = {"flight": flight.name, "flight_data": flight, "k": constants, "t0": t0, "u0": u0, "CX0": cx0,
            "v0": 0.0, "w0": 0.0, "y0": 0.0, "z0": 0.0, "p0": 0.0, "theta0": 0.0, "psi0": 0.0, "dtheta0": 0.0,
            "dpsi0": 0.0, "angles": None, "modes": None}
    x_a, theta = _series(flight, "theta")
    x_b, psi = _series(flight, "psi")
    both = np.intersect1d(x_a, x_b)
    if len(both) >= 8:
        path_turn = _range.G * both / u0**2 / DEG  # gravity turns the path down (deg)
        xi = np.interp(both, x_b, psi) + 1j * (np.interp(both, x_a, theta) + path_turn)
        shot["angles"] = (both, xi)
        exponents = _guarded(matrix_pencil, *_uniform(both, xi), 3)
        if exponents is not None and np.all(np.isfinite(exponents)):
            constant = int(np.argmin(np.abs(exponents)))
            modes = np.array([exponents[j] for j in range(3) if j != constant])
            modes = _best_pair(both, xi, modes)
            shot["modes"] = modes[np.argsort(-np.abs(modes.imag))]
    return shot


#: The grid on which `_best_pair` searches the second mode: frequencies (fractions of
#: the anchor's) and damping rates (1/m).
PAIR_FREQUENCIES = np.linspace(-1.0, 1.0, 201)
PAIR_DAMPINGS = np.linspace(0.0, 0.05, 11)


def _best_pair(x, xi, modes):
    """The two modes of the angular motion, robust to a pencil that misses the weaker
    one (a shot whose slow arm is small next to the noise): each pencil mode in turn
    is the anchor, the other is searched on a grid of frequencies (up to the
    anchor's, either sense) and damping rates, the amplitudes of the anchor, the
    searched mode and a constant fitted linearly; the pair of least residual wins
    (the pencil's own pair among them)."""
    best, best_ssr = modes, _pair_ssr(x, xi, modes[None])[0]
    for anchor in modes:
        grid = (-PAIR_DAMPINGS[:, None] + 1j * abs(anchor.imag) * PAIR_FREQUENCIES[None, :]).ravel()
        grid = grid[np.abs(grid.imag - anchor.imag) > 0.05 * abs(anchor.imag)]
        grid = grid[np.abs(grid.imag) > 1e-3 * abs(anchor.imag)]
        pairs = np.stack([np.full(grid.shape, anchor), grid], axis=1)
        ssr = _pair_ssr(x, xi, pairs)
        k = int(np.argmin(ssr))
        if ssr[k] < best_ssr:
            best, best_ssr = pairs[k], ssr[k]
    return best


def _pair_ssr(x, xi, pairs):
    """Residual sums of squares of `xi` against ``a exp(l1 x) + b exp(l2 x) + c`` for
    every pair ``(G, 2)`` of exponents (normal equations, all pairs at once)."""
    u = x - x[0]
    basis = np.concatenate([np.exp(pairs[:, None, :] * u[None, :, None]), np.ones((len(pairs), len(u), 1))], axis=2)
    gram = np.einsum("gsi,gsj->gij", basis.conj(), basis)
    rhs = np.einsum("gsi,s->gi", basis.conj(), xi)
    with np.errstate(all="ignore"):
        coef = np.linalg.solve(gram + 1e-12 * np.eye(3), rhs[..., None])[..., 0]
    fitted = np.einsum("gsi,gi->gs", basis, coef)
    ssr = np.sum(np.abs(xi[None, :] - fitted) ** 2, axis=1)
    return np.where(np.isfinite(ssr), ssr, np.inf)


def _angular(shot, modes):
    """Linear theory of the angular motion (McCoy ch. 10, in distance) at the shared
    `modes`: Cma, Cmq (moment share), the spin, and the shot's initial angles and rates
    from the amplitudes of the two modes and a constant."""
    k, u0 = shot["k"], shot["u0"]
    iy, ix, d, rho = k["Iy"], k["Ix"], k["diameter"], k["rho"]
    area = _range.reference_area(d)
    frequencies, dampings = modes.imag, -modes.real  # rad/m; 1/m, > 0 decaying
    x, xi = shot["angles"]
    amplitudes = mode_amplitudes(x, xi, np.concatenate([modes, [0.0]]))
    xi0 = amplitudes.sum()
    dxi0 = (amplitudes[:2] * modes).sum()
    cmq_moment = -2.0 * iy * float(np.sum(dampings)) / (rho * area * d**2)
    return {"Cma": 2.0 * iy * float(np.prod(frequencies)) / (rho * area * d),  # phi_f phi_s = M
            "p0": -float(np.sum(frequencies)) * u0 * iy / ix,  # phi_f + phi_s = -P
            "Cmq_moment": cmq_moment, "psi0": float(xi0.real), "theta0": float(xi0.imag),
            "dpsi0": float(dxi0.real), "dtheta0": float(dxi0.imag) - _range.G / u0**2 / DEG,
            "xi": (amplitudes, modes)}


def _uniform(x, values):
    """``(x - x0, values)`` on equally spaced stations: the data as they are where the
    stations are (within 1% of a spacing), else a cubic spline through them (a
    range's stations carry a few samples per fast cycle: linear interpolation would
    lose it)."""
    spacing = np.diff(x)
    uniform = np.linspace(x[0], x[-1], len(x))
    if np.max(np.abs(x - uniform)) <= 0.01 * np.mean(spacing):
        return x - x[0], values
    index = np.clip(np.searchsorted(x, uniform, side="right") - 1, 0, len(x) - 2)
    dx = uniform - x[index]
    parts = []
    for component in (values.real, values.imag):
        a, b, c, d = spline_coefficients(x, component)[index].T
        parts.append(a + dx * (b + dx * (c + dx * d)))
    return uniform - x[0], parts[0] + 1j * parts[1]


def _swerve(shot):
    """``y0, v0, z0, w0`` and CNa from the positions against the doubly integrated
    angles of the modal fit (`_angular`); then Cmq, the damping rates less the normal
    force's share ``rho S (CNa - CX0) / (2 m)``."""
    flight, u0, k = shot["flight_data"], shot["u0"], shot["k"]
    m, rho, area = k["mass"], k["rho"], _range.reference_area(k["diameter"])
    found = {}
    x_y, y = _series(flight, "y")
    x_z, z = _series(flight, "z")
    modal = shot.get("xi")

    def double_integral(x, component):
        if modal is None:
            return np.zeros_like(x)
        amplitudes, modes = modal
        # twice integrated from 0: sum a_j exp(l_j x) over the oscillating modes (the mean is the path)
        value = np.sum([a * (np.exp(l * x) - 1.0 - l * x) / l**2 for a, l in zip(amplitudes[:2], modes)], axis=0)
        return (value.real if component == "y" else value.imag) * DEG

    rows, targets = [], []
    for channel, xs, values, sign in (("y", x_y, y, 1.0), ("z", x_z, z, -1.0)):
        if len(xs) < 4:
            continue
        drop = _range.G * xs**2 / (2 * u0**2) if channel == "z" else np.zeros_like(xs)
        design = np.zeros((len(xs), 5))
        offset = 0 if channel == "y" else 2
        design[:, offset] = 1.0
        design[:, offset + 1] = xs
        design[:, 4] = sign * double_integral(xs, channel)
        rows.append(design)
        targets.append(values - drop)
    if not rows:
        return found
    design, target = np.concatenate(rows), np.concatenate(targets)
    used = np.any(design != 0, axis=0)
    solution = np.zeros(5)
    solution[used] = np.linalg.lstsq(design[:, used], target, rcond=None)[0]
    found.update({"y0": solution[0], "v0": solution[1] * u0, "z0": solution[2], "w0": solution[3] * u0})
    if used[4] and modal is not None:
        found["CNa"] = float(2.0 * m * solution[4] / (rho * area))
        if "Cmq_moment" in shot:  # the lift's share of the damping rates
            found["Cmq"] = shot["Cmq_moment"] + k["Iy"] / (m * k["diameter"] ** 2) * (found["CNa"] - shot["CX0"])
    elif "Cmq_moment" in shot:
        found["Cmq"] = shot["Cmq_moment"]
    return found


def build(laws=None) -> Model:
    """`six-dof` with the coefficients of `laws` (``{coefficient: Mach knots}``)
    varying with Mach number, piecewise linearly between the knots (two knots:
    linear in Mach); the knot values ``CX0_1``, ``CX0_2``, ... replace the coefficient
    among the unknowns. ``build()`` is the catalog model."""
    laws = _range.check_laws(laws, COEFFICIENTS[:-1], "six-dof")
    coefficients = _range.expand(COEFFICIENTS, laws)
    roles = {}
    for name, role in ROLES.items():
        roles[_range.mach_law_names(name, laws[name])[0] if name in laws else name] = role
    field = make_vector_field(laws)
    return Model(
        name=_range.law_name("six-dof", laws),
        states=STATES,
        coefficients=coefficients,
        vector_field=field,
        density_variant=scaled_coefficients(field, [c for c in coefficients if c != "g"]),
        channels=CHANNELS,
        observe=observe,
        constants=CONSTANTS,
        optional=CHANNELS,
        check_data=_range.check_data,
        held={"g": _range.G},
        roles=roles,
        start=six_dof_start,
        initial=initial_state,
        initial_names=INITIAL,
        units=_range.law_units(UNITS, laws),
        length_unit="m",
        mach_laws=_range.mach_laws_of(laws),
        mach_variant=lambda coefficient, reference: build({**laws, coefficient: _range.MachSlope(reference)}),
        description=(
            "Rigid axially symmetric projectile in six degrees of freedom (McCoy's formulation: body axis and "
            "angular momentum vectors), x down range, SI units; time, swerve and pitch/yaw fitted together."
            + _range.law_description(laws)
        ),
        example=EXAMPLE,
    )


#: A 20 mm-class spin-stabilised shell at Mach 2.7, 50 stations over 150 m, at the
#: noise of spark ranges (1 microsecond, 0.5 mm, 0.1 deg).
SHELL = {"mass": 0.10, "Ix": 4.0e-6, "Iy": 6.0e-5, "diameter": 0.02, "rho": 1.2, "sound_speed": 340.0}
TRUTH = {"CX0": 0.30, "CX2": 4.0, "CNa": 2.8, "Cma": 2.0, "Cmq": -12.0, "CYpa": -0.3, "Cnpa": 0.4, "Clp": -0.02,
         "t0": 0.001, "y0": 0.002, "z0": -0.001, "u0": 920.0, "v0": 0.6, "w0": -0.4, "theta0": 1.5, "psi0": -1.0,
         "dtheta0": 0.05, "dpsi0": 0.08, "p0": 12000.0}
EXAMPLE = Example(TRUTH, stations=50, length=150.0, first=2.0, constants=SHELL,
                  noise={"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1})

MODEL = build()
