"""What the range models (`six-dof`, `point-mass`) share: the frame, the air, the
drag law and coefficients that vary with Mach number.

Frame (right-handed, fixed to the range): X down range (the independent variable x),
Y across the range to the right seen from the gun, Z down; gravity ``(0, 0, g)``.
Units SI: m, s, kg, kg m^2, kg/m^3; angles of the data in degrees.

A coefficient that depends on Mach number is a *Mach law*: its values at knots in
Mach number, joined by straight lines and continued by the end segments' lines
outside the knots. Two knots make it linear in Mach. `mach_law_names` names the
knot values ``CX0_1``, ``CX0_2``, ... of a coefficient ``CX0``; the knots themselves
are part of the model (`six_dof.build`, `point_mass.build`). A `MachSlope` law keeps
the coefficient and adds its slope per unit Mach about a reference Mach number,
``CX0 + CX0_M (M - M_ref)``: the form diagnosis tries (the model with the slope at 0
is the model without it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from .._errors import ModelError

#: Standard gravity, m/s^2 (held; fix ``g`` for another value or unit).
G = 9.80665

#: Radians per degree: the data's angles are in degrees.
DEG = math.pi / 180.0

#: The known per-shot constants both range models read (columns of the data).
AIR = ("rho", "sound_speed")


def reference_area(diameter):
    """``pi d^2 / 4``, the reference area of the coefficients."""
    return math.pi / 4.0 * diameter**2


class MachSlope:
    """A Mach law ``c + c_M (M - reference)``: the coefficient at the `reference` Mach
    number and its slope ``c_M`` per unit Mach (a new unknown)."""

    def __init__(self, reference: float):
        self.reference = float(reference)
        if not np.isfinite(self.reference):
            raise ModelError(f"MachSlope: reference Mach number must be finite, got {reference!r}")

    def __eq__(self, other):
        return isinstance(other, MachSlope) and other.reference == self.reference

    def __hash__(self):
        return hash(("MachSlope", self.reference))

    def __repr__(self):
        return f"MachSlope({self.reference:g})"


def slope_name(name: str) -> str:
    """The slope per unit Mach of coefficient `name` in a `MachSlope` law: ``CX0_M``."""
    return f"{name}_M"


def check_laws(laws: Mapping[str, tuple], coefficients: tuple[str, ...], model: str) -> dict[str, tuple]:
    """`laws` ``{coefficient: knots in Mach, or a MachSlope}`` checked: known
    coefficients, at least two finite, increasing knots each."""
    checked = {}
    for name, knots in dict(laws or {}).items():
        where = f"{model}: Mach law of {name!r}"
        if name not in coefficients:
            raise ModelError(f"{where}: not a coefficient; coefficients: {', '.join(coefficients)}")
        if isinstance(knots, MachSlope):
            checked[name] = knots
            continue
        knots = tuple(float(k) for k in np.atleast_1d(knots))
        if len(knots) < 2 or not all(np.isfinite(knots)) or np.any(np.diff(knots) <= 0):
            raise ModelError(f"{where}: needs two or more increasing Mach numbers, got {knots}")
        checked[name] = knots
    return checked


def mach_law_names(name: str, knots) -> tuple[str, ...]:
    """The unknowns of a Mach law: the coefficient's values at its knots (or, for a
    `MachSlope`, the coefficient and its slope)."""
    if isinstance(knots, MachSlope):
        return (name, slope_name(name))
    return tuple(f"{name}_{k + 1}" for k in range(len(knots)))


def expand(coefficients: tuple[str, ...], laws: Mapping[str, tuple]) -> tuple[str, ...]:
    """The coefficients with every Mach-law coefficient replaced by its knot values."""
    out = []
    for name in coefficients:
        out.extend(mach_law_names(name, laws[name]) if name in laws else (name,))
    return tuple(out)


def coefficient(coef: Mapping, name: str, mach, laws: Mapping[str, tuple]):
    """Coefficient `name` at Mach number `mach`: its value, or its Mach law there."""
    if name not in laws:
        return coef[name]
    knots = laws[name]
    if isinstance(knots, MachSlope):
        return coef[name] + coef[slope_name(name)] * (mach - knots.reference)
    values = [coef[n] for n in mach_law_names(name, knots)]
    value = values[0] + (values[1] - values[0]) * (mach - knots[0]) / (knots[1] - knots[0])
    for k in range(1, len(knots) - 1):  # beyond knot k the next segment's line
        segment = values[k] + (values[k + 1] - values[k]) * (mach - knots[k]) / (knots[k + 1] - knots[k])
        value = jnp.where(mach > knots[k], segment, value)
    return value


def law_units(units: Mapping[str, str], laws: Mapping[str, tuple]) -> dict[str, str]:
    """The units with each Mach-law coefficient's unit given to its knot values."""
    out = dict(units)
    for name, knots in laws.items():
        unit = out.pop(name, "")
        out.update({n: unit for n in mach_law_names(name, knots)})
        if isinstance(knots, MachSlope):
            out[slope_name(name)] = f"{unit} per Mach" if unit not in ("", "1") else "per Mach"
    return out


def _law_text(name, knots) -> str:
    if isinstance(knots, MachSlope):
        return f"{name} + {slope_name(name)} (M - {knots.reference:g})"
    return f"{name} at Mach {', '.join(f'{k:g}' for k in knots)} ({', '.join(mach_law_names(name, knots))})"


def law_description(laws: Mapping[str, tuple]) -> str:
    if not laws:
        return ""
    parts = [_law_text(name, knots) for name, knots in laws.items()]
    return " Mach laws (piecewise linear in Mach): " + "; ".join(parts) + "."


def law_name(base: str, laws: Mapping[str, tuple]) -> str:
    """``six-dof`` or ``six-dof[CX0(M 2,2.5)]``: the catalog name of a variant."""
    if not laws:
        return base
    def one(n, ks):
        if isinstance(ks, MachSlope):
            return f"{n}+{slope_name(n)}(M-{ks.reference:g})"
        return f"{n}(M {'/'.join(f'{k:g}' for k in ks)})"

    return base + "[" + ",".join(one(n, ks) for n, ks in laws.items()) + "]"


def time_of_flight_start(x, t, mass, diameter, rho):
    """``(t0, u0, CX0)`` from the time of arrival along the range.

    With drag alone the speed decays as ``u = u0 exp(-k x)``, ``k = rho S CX0 /
    (2 m)``, so ``t = t0 + (exp(k x) - 1) / (k u0) ~ t0 + x / u0 + k x^2 / (2 u0)``:
    a quadratic fit of t against x gives t0, u0 and k (then CX0)."""
    c2, c1, c0 = np.polyfit(x, t, 2)
    u0 = 1.0 / c1
    k = 2.0 * c2 / c1
    return float(c0), float(u0), float(2.0 * mass * k / (rho * reference_area(diameter)))


#: Largest |angle| that a shot's pitch and yaw may all stay below before they are taken
#: for radians: 0.2 deg is two noise sigmas of a spark range's angles (~0.1 deg), so a
#: motion that small in degrees would not be measurable, while 0.2 rad is 11 deg.
RADIANS_BELOW = 0.2


def check_data(model, flight) -> None:
    """What a range's data must be (`Model.check_data`), as one-line `DataError`\\ s
    naming the shot and the station:

    - the known constants positive (mass, inertias, diameter, density, speed of sound);
    - the optional ``twist`` (calibers per turn of the rifling) finite and non-zero;
    - at least one of the model's channels in the data;
    - the time of arrival increasing down the range;
    - no station with a position (y, z) but no time of arrival;
    - angles in degrees: a shot whose every pitch and yaw lies below `RADIANS_BELOW`
      in magnitude was given in radians.
    """
    from .._errors import DataError

    where = f"shot {flight.name!r}"
    for name in model.constants:
        if name in flight.columns:
            value = np.asarray(flight.columns[name], dtype=float)
            if np.any(np.isfinite(value) & (value <= 0)):
                raise DataError(f"{where}: known constant {name!r} must be positive, got {value[value <= 0][0]:g}")
    if "twist" in flight.columns:  # optional: the rifling, which the six-dof start reads
        twist = np.asarray(flight.columns["twist"], dtype=float)
        if np.any(twist == 0) or np.any(np.isinf(twist)):
            raise DataError(f"{where}: column 'twist' (calibers per turn of the rifling, negative left-handed) "
                            f"must be finite and non-zero, got {twist[(twist == 0) | np.isinf(twist)][0]:g}")
    if "phi" in flight.columns and "phi" not in model.channel_names:
        import warnings

        warnings.warn(f"the data carry roll angles 'phi', which model {model.name!r} does not fit; "
                      "model 'six-dof-roll' fits them", stacklevel=2)
    present = [c for c in model.channel_names if c in flight.columns]
    if not present:
        raise DataError(f"{where}: none of the channels {', '.join(model.channel_names)} of model {model.name!r} "
                        f"is in the data (columns: {', '.join(flight.columns) or 'none'})")
    x = flight.x
    time = np.asarray(flight.columns["t"], dtype=float) if "t" in flight.columns else np.full(len(x), np.nan)
    timed = np.isfinite(time)
    for channel in ("y", "z"):
        if channel in flight.columns:
            untimed = np.isfinite(np.asarray(flight.columns[channel], dtype=float)) & ~timed
            if np.any(untimed):
                station = x[np.argmax(untimed)]
                raise DataError(f"{where}: station x = {station:g} has a position ({channel}) but no time of "
                                "arrival t; give its time or leave its position out")
    order = np.nonzero(timed)[0]
    falls = np.nonzero(np.diff(time[order]) <= 0)[0]
    if len(falls):
        a, b = order[falls[0]], order[falls[0] + 1]
        raise DataError(f"{where}: time of arrival does not increase down the range: t = {time[b]:g} s at "
                        f"station x = {x[b]:g}, after t = {time[a]:g} s at x = {x[a]:g}")
    angles = [np.asarray(flight.columns[c], dtype=float) for c in ("theta", "psi")
              if c in model.channel_names and c in flight.columns]
    values = np.concatenate([a[np.isfinite(a)] for a in angles]) if angles else np.zeros(0)
    if len(values) >= 4 and np.max(np.abs(values)) < RADIANS_BELOW:
        raise DataError(f"{where}: the angles theta, psi look like radians (every one below {RADIANS_BELOW:g} in "
                        f"magnitude, largest {np.max(np.abs(values)):.3g}); the model reads degrees: multiply "
                        "them by 180/pi")


def mach_laws_of(laws: Mapping[str, tuple], drag: str = "CX0"):
    """`Model.mach_laws` of a range model: ``fn(coef, mach) -> {coefficient: (value,
    unknowns)}`` for the drag and every coefficient with a law; with ``coef`` None,
    ``{coefficient: (label, unknowns)}`` (what the curves are and what they depend on)."""
    names = [drag] + [n for n in laws if n != drag]

    def mach_laws(coef, mach):
        out = {}
        for name in names:
            unknowns = mach_law_names(name, laws[name]) if name in laws else (name,)
            if coef is None:
                out[name] = (_law_text(name, laws[name]) if name in laws else f"{name} (no Mach law)", unknowns)
            else:
                out[name] = (np.asarray(coefficient(coef, name, np.asarray(mach, dtype=float), laws), dtype=float)
                             * np.ones_like(np.asarray(mach, dtype=float)), unknowns)
        return out

    return mach_laws
