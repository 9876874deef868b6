"""Fitted constants as tabulated aerodynamic coefficients, with propagated uncertainties.

The catalog models are written per unit distance ``x`` along the path (primes d/dx,
angles in degrees, rates in rad/L). With a straight path flown at constant speed V
(d/dt = V d/dx) and the moments of linear theory, the pitching moment about the
centre of gravity is ::

    M_y = (rho V^2 / 2) S d [Cm_alpha alpha + (Cmq + Cm_alpha_dot) (q d / V)]      (convention "qd/V")

and dividing ``Iy V^2 alpha''`` by it term by term gives, for the coefficients of
``alpha'' + A1 alpha' + A2 alpha = 0`` (Eq. 2 and 9; per unit density ratio for Eq. 10)::

    A2 = -(rho S d / (2 Iy)) Cm_alpha                                               (1)
    A1 = -(rho S d^2 / (2 Iy)) (Cmq + Cm_alpha_dot) + (rho S / (2 m)) (CL_alpha - CD) (2)

The last term of (2) is the lift's (and the deceleration's) share of the observed
damping: the angle of attack is the body's angle minus the path's, and the path turns
by ``(rho S / 2m) CL_alpha alpha`` per unit distance. With k = rho S d / (2 m) and the
radius of gyration ky^2 = Iy / (m d^2), (2) reads ``A1 d = -k [ky^-2 (Cmq + Cm_alpha_dot)
- CL_alpha + CD]``, the H of linear theory. It is applied only when `Reference` gives
`lift_slope` (CL_alpha or CN_alpha, per rad) or `drag_coefficient` (CD); by default
both are 0 and all of A1 is attributed to the moment (as the paper's Eq. 9 does).

Conversions made here (f = 1 for ``convention="qd/V"``, f = 2 for ``"qd/2V"``, the
NASA Ames convention and the default: coefficients per ``q d / 2V`` are twice those
per ``q d / V``; the static ones do not change)::

    Cm_alpha            = -(2 Iy / (rho S d)) * static                       [1/rad]
    Cm_alpha3           = -(2 Iy / (rho S d)) * static_cubic * u             [1/rad^3]
    Cmq + Cm_alpha_dot  = f [ky^2 (CL_alpha - CD) - (2 Iy / (rho S d^2)) * damping]   [1/rad]
    damping, per alpha^2 = -f (2 Iy / (rho S d^2)) * damping_cubic * u      [1/rad^3]
    Cm_p_alpha          = -f (2 Iy / (rho S d^2)) * (M - (Ix/Iy) (rho S / 2m) CL_alpha)   [1/rad^2]
    spin                = p d / f                                            [rad] (pd/V or pd/2V)

``static`` etc. are the coefficients with those roles (`Model.roles`): C3/A2/B2/K,
C4/K3, C1/A1/B1/D, C2, and M. ``u = (180/pi)^2`` converts a cubic coefficient given
per deg^2 (the unit of C2, C4 in ``pitch-cubic``) to per rad^2; ``rolling-trim``'s K3
multiplies ``sin^2(alpha_t)`` and needs no conversion (its Cm_alpha3 is the
coefficient of sin^3 in ``Cm = Cm_alpha sin(alpha) + Cm_alpha3 sin^3(alpha)``).

Magnus: in the complex angle xi = beta + i alpha the tricyclic models carry the term
``i M p xi`` next to the static ``A2 xi``; Cm_p_alpha is defined from M exactly as
Cm_alpha is from A2, per unit spin parameter pd/V (or pd/2V), after removing the lift's
share ``(Ix/Iy)(rho S / 2m) CL_alpha`` that the gyroscopic term picks up from the path
turning. Sign conventions of Cm_p_alpha differ between references: compare with the
equation of motion of yours. Its row appears only where M is free in the fit.

Trim: ``trim`` is the static trim angle, where the moment vanishes at zero rates. For
the tricyclic models that is ``|A3 + i A4| / A2`` (deg), the zero-roll limit of the
particular solution of Eq. 9, ``xi_trim = K exp(-i p x)`` with ::

    K = -(A3 + i A4) / (A2 - p^2 + (Ix/Iy) p^2 + i p (M - A1))                 (3)

and ``trim_arm`` = |K| (deg) is that particular solution at the fitted roll rate: the
trim angle the rolling body actually flies at (amplified near roll resonance). For
``rolling-trim`` the ``trim`` coefficient is already the static trim angle (deg).

Density models (Eq. 10): B1..B4 are A1..A4 per unit density ratio, so the conversion
uses `Reference.rho` as the density at ratio 1 (for an absolute ``density`` column
pass ``rho=1`` in its unit); ``trim_arm`` is then that of a flight at ratio 1.

Units must be consistent: ``x`` of the data, `d` and the lengths in `S`, `Iy`, `Ix` in
one length unit; `rho`, `m`, `Iy` in one mass unit (kg/m^3, kg, kg m^2 or slug/ft^3,
slug, slug ft^2). V only serves the roll rate in time units.

Uncertainties: linear propagation, ``Sigma_c = J Sigma J^T``, with `Sigma` the fit's
covariance of its free unknowns and J the Jacobian of the conversion by `jax.jacfwd`.
The reference quantities are taken as exact.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import DataError, ParameterError
from ._text import cell
from ._cache import quiet_checks

CONVENTIONS = {"qd/V": 1.0, "qd/2V": 2.0}
_DEG2 = (180.0 / math.pi) ** 2


@dataclasses.dataclass(frozen=True, kw_only=True)
class Reference:
    """Reference quantities of one flight (or of all), in consistent units.

    **Arguments:**

    - `rho`: air density [kg/m^3 or slug/ft^3]; for the density models, the density
      at which the ``density`` column is 1.
    - `S`: reference area [m^2 or ft^2].
    - `d`: reference length (diameter) [m or ft], in the length unit of ``x``.
    - `Iy`: transverse (pitch) moment of inertia [kg m^2 or slug ft^2].
    - `m`: mass [kg or slug]; needed only with `lift_slope` or `drag_coefficient`.
    - `Ix`: axial moment of inertia; used (with `lift_slope`) for the Magnus
      coefficient, otherwise the data's ``Ix_Iy`` is used where needed.
    - `V`: flight speed [m/s or ft/s]; needed only for the roll rate in rad/s.
    - `lift_slope`: CL_alpha (or CN_alpha) per rad, removed from the damping and the
      Magnus term (default 0: not removed).
    - `drag_coefficient`: CD, removed from the damping with the lift (default 0).
    """

    rho: float
    S: float
    d: float
    Iy: float
    m: float | None = None
    Ix: float | None = None
    V: float | None = None
    lift_slope: float = 0.0
    drag_coefficient: float = 0.0

    def __post_init__(self):
        for name in ("rho", "S", "d", "Iy", "m", "Ix", "V"):
            value = getattr(self, name)
            if value is None and name in ("m", "Ix", "V"):
                continue
            if not _positive(value):
                raise ParameterError(f"Reference: {name} must be a positive finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("lift_slope", "drag_coefficient"):
            value = getattr(self, name)
            if not _finite(value):
                raise ParameterError(f"Reference: {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if (self.lift_slope or self.drag_coefficient) and self.m is None:
            raise ParameterError("Reference: lift_slope/drag_coefficient need the mass m")

    @property
    def ky2(self) -> float | None:
        """Transverse radius of gyration squared in calibers, Iy / (m d^2)."""
        return None if self.m is None else self.Iy / (self.m * self.d**2)


def _finite(value) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def _positive(value) -> bool:
    return _finite(value) and float(value) > 0


@dataclasses.dataclass(frozen=True)
class Coefficient:
    """One converted coefficient.

    `flight` is None for a value shared by every flight; `stderr` is None where the
    value depends on no free unknown or on one the data cannot determine.
    """

    name: str
    value: float
    stderr: float | None
    flight: str | None
    unit: str
    description: str

    @property
    def relative_error(self) -> float | None:
        if self.stderr is None or self.value == 0:
            return None
        return self.stderr / abs(self.value)


@dataclasses.dataclass(frozen=True, eq=False)
class CoefficientTable:
    """The tabulated coefficients of a fit: `rows` (`Coefficient`), shared rows once,
    per-flight rows once per flight; `covariance` between the rows (propagated)."""

    model: str
    convention: str
    rows: tuple[Coefficient, ...]
    covariance: np.ndarray

    @property
    def names(self) -> tuple[str, ...]:
        """The coefficient names present, in table order."""
        return tuple(dict.fromkeys(r.name for r in self.rows))

    def __iter__(self):
        return iter(self.rows)

    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, name) -> bool:
        return name in self.names

    def get(self, name: str, flight: str | None = None) -> Coefficient:
        """The row `name` (of `flight` where the value is per flight)."""
        rows = [r for r in self.rows if r.name == name]
        if not rows:
            raise KeyError(f"no coefficient {name!r}; coefficients: {', '.join(self.names)}")
        shared = [r for r in rows if r.flight is None]
        if shared:
            return shared[0]
        if flight is None:
            raise KeyError(f"{name!r} is per flight ({', '.join(r.flight for r in rows)}); give the flight")
        for r in rows:
            if r.flight == flight:
                return r
        raise KeyError(f"no {name!r} for flight {flight!r}")

    def __getitem__(self, name: str) -> Coefficient:
        return self.get(name)

    def values(self, flight: str | None = None) -> dict[str, float]:
        """``{name: value}`` for `flight` (shared rows plus its own)."""
        return {n: self.get(n, flight).value for n in self.names
                if any(r.name == n and r.flight in (None, flight) for r in self.rows)}

    def _repr_markdown_(self) -> str:  # Jupyter shows the table
        return self.summary()

    def summary(self) -> str:
        """A Markdown table: coefficient, flight, value ± standard error, unit, meaning."""
        lines = [f"## Aerodynamic coefficients of `{self.model}` (convention {self.convention})", "",
                 "| coefficient | flight | value | std. error | relative | unit | meaning |",
                 "|---|---|---|---|---|---|---|"]
        for r in self.rows:
            stderr = "" if r.stderr is None else f"{r.stderr:.3g}"
            rel = "" if r.relative_error is None else f"{100 * r.relative_error:.3g}%"
            lines.append(f"| {r.name} | {cell(r.flight or 'all')} | {r.value:.6g} | {stderr} | {rel} | {r.unit} "
                         f"| {r.description} |")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def to_dict(self) -> dict:
        """``{"model", "convention", "coefficients": [{name, flight, value, stderr, unit,
        description}]}`` (JSON-ready)."""
        return {"model": self.model, "convention": self.convention,
                "coefficients": [dataclasses.asdict(r) for r in self.rows]}

    def to_dataframe(self):
        """A pandas DataFrame, one row per coefficient (and flight)."""
        import pandas as pd

        return pd.DataFrame([dataclasses.asdict(r) for r in self.rows])


# -- the conversions ----------------------------------------------------------------------------


def _cubic_factor(model, coefficient) -> float:
    """(180/pi)^2 for a cubic coefficient per deg^2, else 1 (see the module docstring)."""
    return _DEG2 if "deg^2" in model.units.get(coefficient, "") else 1.0


def _definitions(model, magnus_free: bool, reference: Reference, factor: float, ix_iy: float | None):
    """``[(name, unit, description, fn(values) -> scalar)]`` for the model's roles."""
    roles = {}
    for coefficient, role in model.roles.items():
        roles.setdefault(role, []).append(coefficient)
    first = {role: names[0] for role, names in roles.items()}
    rho, S, d, Iy = reference.rho, reference.S, reference.d, reference.Iy
    moment = 2 * Iy / (rho * S * d)  # Cm per unit of a restoring coefficient (1/L^2), Eq. 1
    rate = 2 * Iy / (rho * S * d**2)  # Cm per unit of a damping coefficient (1/L), Eq. 2
    lift_path = 0.0 if reference.m is None else rho * S / (2 * reference.m)  # path turn, rad/L per rad of CL
    lift_damping = 0.0 if reference.ky2 is None else reference.ky2 * (reference.lift_slope - reference.drag_coefficient)
    rows = []
    if "static" in first:
        c = first["static"]
        rows.append(("Cm_alpha", "1/rad", "pitching-moment slope", lambda v, c=c: -moment * v[c]))
    if "static-cubic" in first:
        c = first["static-cubic"]
        u = _cubic_factor(model, c)
        form = "Cm = Cm_alpha alpha + Cm_alpha3 alpha^3" if u != 1.0 else \
            "Cm = Cm_alpha sin(alpha) + Cm_alpha3 sin^3(alpha)"
        rows.append(("Cm_alpha3", "1/rad^3", f"cubic static moment, {form}", lambda v, c=c, u=u: -moment * u * v[c]))
    if "damping" in first:
        c = first["damping"]
        what = "pitch damping" + (" (lift and drag removed)" if lift_damping else "")
        rows.append(("Cmq+Cm_alpha_dot", "1/rad", what,
                     lambda v, c=c: factor * (lift_damping - rate * v[c])))
    if "damping-cubic" in first:
        c = first["damping-cubic"]
        u = _cubic_factor(model, c)
        rows.append(("Cmq+Cm_alpha_dot_alpha2", "1/rad^3",
                     "change of the pitch damping per alpha^2 (rad^2)", lambda v, c=c, u=u: -factor * rate * u * v[c]))
    trims = roles.get("trim", [])
    static = first.get("static")
    if len(trims) == 2 and static is not None:
        s, c = trims
        rows.append(("trim", "deg", "static trim angle abs(A3 + i A4) / A2",
                     lambda v, s=s, c=c: jnp.sqrt(v[s] ** 2 + v[c] ** 2) / jnp.abs(v[static])))
        if ix_iy is not None and "roll-rate" in first:
            p, damping, magnus = first["roll-rate"], first.get("damping"), first.get("magnus")

            def trim_arm(v, s=s, c=c, p=p):
                roll = v[p]
                magnus_term = v[magnus] if magnus else 0.0
                damping_term = v[damping] if damping else 0.0
                real = v[static] - roll**2 + ix_iy * roll**2
                imag = roll * (magnus_term - damping_term)
                return jnp.sqrt((v[s] ** 2 + v[c] ** 2) / (real**2 + imag**2))

            rows.append(("trim_arm", "deg", "rolling trim angle abs(K), the particular solution of Eq. 9", trim_arm))
    elif len(trims) == 1 and model.units.get(trims[0]) == "deg":
        t = trims[0]
        rows.append(("trim", "deg", "static trim angle", lambda v, t=t: v[t]))
    magnus = first.get("magnus")
    if magnus is not None and magnus_free:
        ratio = (reference.Ix / reference.Iy) if reference.Ix is not None else ix_iy
        lift_magnus = 0.0
        if reference.lift_slope:
            if ratio is None:
                raise ParameterError("coefficients: the Magnus lift correction needs Reference.Ix or the data's Ix_Iy")
            lift_magnus = ratio * lift_path * reference.lift_slope
        rows.append(("Cm_p_alpha", "1/rad^2", "Magnus moment per spin parameter",
                     lambda v, m=magnus: -factor * rate * (v[m] - lift_magnus)))
    if "roll-rate" in first:
        p = first["roll-rate"]
        rows.append(("spin", "rad", "spin parameter pd/V" if factor == 1 else "spin parameter pd/2V",
                     lambda v, p=p: v[p] * d / factor))
        if reference.V is not None:
            rows.append(("roll_rate", "rad/s", "roll rate p V", lambda v, p=p: v[p] * reference.V))
    return rows


def _flight_constant(flight, name):
    try:
        return flight.constant(name)
    except DataError:  # checked when the problem was built; absent here means unused
        return None


def coefficients(result, reference, *, convention: str = "qd/2V"):
    """The fitted constants of `result` as tabulated aerodynamic coefficients.

    **Arguments:**

    - `result`: a `FitResult` of any catalog model (roles find the static moment,
      damping, trim and Magnus coefficients).
    - `reference`: a `Reference`, or ``{flight: Reference}`` covering every flight.
    - `convention`: ``"qd/2V"`` (default, NASA) or ``"qd/V"``: the rate that
      non-dimensionalises damping and Magnus (qd/2V values are twice the qd/V ones).

    **Returns:** a `CoefficientTable`: Cm_alpha, Cmq+Cm_alpha_dot, trim (deg) and
    trim_arm (tricyclic models), Cm_p_alpha (where M is free), Cm_alpha3 and the
    damping's alpha^2 term (where the model has them), spin, roll_rate (with V).
    A value that differs between flights (per-flight coefficients, references or
    Ix_Iy) has one row per flight, else one shared row. Standard errors are
    propagated linearly from ``result.covariance``.
    """
    if convention not in CONVENTIONS:
        raise ParameterError(f"coefficients: unknown convention {convention!r}; use 'qd/V' or 'qd/2V'")
    factor = CONVENTIONS[convention]
    problem, model = result.problem, result.model
    if "pitching-moment" in model.roles.values():
        raise ParameterError(f"coefficients: model {model.name!r} fits the aerodynamic coefficients themselves "
                             "(Cma, Cmq, ...); read them from result.parameters")
    layout = problem.layout
    flights = list(problem.flights)
    references = _references(reference, [f.name for f in flights])
    free = layout.free
    theta = jnp.array([result.parameters[n].value for n in free], dtype=float)
    fixed = jnp.array([result.parameters[n].value for n in layout.fixed], dtype=float)
    covariance = np.asarray(result.covariance, dtype=float).reshape(len(free), len(free))
    undetermined = np.array([not result.parameters[n].determined for n in free], dtype=bool)
    magnus = model.coefficient_with_role("magnus")
    magnus_free = magnus is not None and any(layout.base[n] == magnus for n in free)
    per_flight = []
    for index, flight in enumerate(flights):
        ix_iy = _flight_constant(flight, "Ix_Iy") if "Ix_Iy" in model.constants else None
        spec = (model, magnus_free, references[flight.name], factor, ix_iy)
        definitions = _definitions(*spec)
        rows = {}
        if definitions:
            slots = jnp.asarray(layout.coefficient_slots[index])
            values, jac = (np.asarray(a) for a in _convert(spec, theta, fixed, slots))
            rows = {name: (unit, text, values[k], jac[k]) for k, (name, unit, text, _) in enumerate(definitions)}
        per_flight.append(rows)
    return _table(model.name, convention, [f.name for f in flights], per_flight, covariance, undetermined)


@quiet_checks
@functools.partial(jax.jit, static_argnums=0)
def _convert(spec, theta, fixed, slots):
    """The converted values and their Jacobian with respect to the free unknowns
    (compiled once per model, reference, convention and Ix_Iy)."""
    model = spec[0]
    definitions = _definitions(*spec)

    def convert(t):
        full = jnp.concatenate([t, fixed])
        values = dict(zip(model.coefficients, full[slots]))
        out = jnp.stack([jnp.asarray(fn(values), dtype=float) for *_, fn in definitions])
        return out, out

    jac, values = jax.jacfwd(convert, has_aux=True)(theta)
    return values, jac.reshape(values.shape[0], theta.shape[0])


def _references(reference, names):
    if isinstance(reference, Reference):
        return {n: reference for n in names}
    if isinstance(reference, Mapping):
        missing = [n for n in names if n not in reference]
        if missing:
            raise ParameterError(f"coefficients: no Reference for flight(s) {', '.join(missing)}")
        for n in names:
            if not isinstance(reference[n], Reference):
                raise ParameterError(f"coefficients: reference of flight {n!r} is not a Reference")
        return dict(reference)
    raise ParameterError(f"coefficients: reference must be a Reference or {{flight: Reference}}, "
                         f"not {type(reference).__name__}")


def _table(model_name, convention, names, per_flight, covariance, undetermined):
    """Rows shared where every flight gives the same value and Jacobian, else per flight."""
    rows, jacobians = [], []
    order = list(dict.fromkeys(name for flight_rows in per_flight for name in flight_rows))
    for name in order:
        present = [(flight, rows_[name]) for flight, rows_ in zip(names, per_flight) if name in rows_]
        _, (unit, text, value0, jac0) = present[0]
        same = len(present) == len(names) and all(
            np.allclose(value0, v, rtol=1e-12, atol=0) and np.allclose(jac0, j, rtol=1e-12, atol=0)
            for _, (_, _, v, j) in present)
        entries = [(None, value0, jac0)] if same else [(f, v, j) for f, (_, _, v, j) in present]
        for flight, value, jac in entries:
            touches = np.abs(jac) > 0
            variance = float(jac @ covariance @ jac)
            determined = touches.any() and not (touches & undetermined).any()
            stderr = math.sqrt(max(variance, 0.0)) if determined else None
            rows.append(Coefficient(name, float(value) + 0.0, stderr, flight, unit, text))  # no -0
            jacobians.append(jac)
    jacobians = np.array(jacobians, dtype=float).reshape(len(rows), covariance.shape[0])
    table_covariance = jacobians @ covariance @ jacobians.T
    table_covariance.flags.writeable = False
    return CoefficientTable(model_name, convention, tuple(rows), table_covariance)


__all__ = ["Reference", "Coefficient", "CoefficientTable", "coefficients", "CONVENTIONS"]
