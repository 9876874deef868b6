"""`Model`: an equation of motion as a pure JAX vector field, with its names.

A model says what is integrated (``states``), what is unknown (``coefficients``, and
the initial value ``s0`` of every state ``s``), what is measured (``channels``) and
what is known about each flight (``constants`` per flight, ``profiles`` along the
path). The independent variable is the distance ``x`` along the flight path (ft or
m, as the data); initial conditions refer to ``x = 0`` of each flight.

The vector field takes and returns dictionaries of named scalars, so that it reads
like the equation it implements::

    def pitch_cubic(x, state, coef, inputs):          # Eq. 2 of Chapman & Kirk
        a, da = state["alpha"], state["dalpha"]
        dda = -(coef["C1"] + coef["C2"] * a**2) * da - (coef["C3"] + coef["C4"] * a**2) * a
        return {"alpha": da, "dalpha": dda}

Known per-flight constants and profiles arrive in ``inputs`` as scalars already
evaluated at ``x`` (a profile such as ``density`` is interpolated along the path).

A model holds everything known about it: its equations, its starting values from
the data (``start``, and ``batch_start`` for many flights at once), the variant
diagnosis tries for a density change along the path (``density_variant``), and an
``example`` flight it fits from its own start, which the tests fit for every
catalog model.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import traceback
import types
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import ModelError

VectorField = Callable[[Any, dict, dict, dict], dict]
Observation = Callable[[Any, dict, dict, dict], dict]

#: Roles a coefficient may play, used by diagnosis and coefficient conversion.
ROLES = (
    "static",  # linear restoring moment (C3, A2)
    "static-cubic",  # cubic restoring term (C4)
    "damping",  # linear damping (C1, A1)
    "damping-cubic",  # cubic damping term (C2)
    "trim",  # trim moment components (A3, A4)
    "magnus",  # Magnus moment
    "roll-rate",  # constant roll rate (p, p0)
    "roll-acceleration",  # roll-rate change along the path (p1)
    "bias",  # constant offset of a measured channel
    "density-gradient",  # relative density change per unit distance
    "pitching-moment",  # pitching-moment slope Cma itself (six-dof; no conversion)
    "pitch-damping",  # pitch-damping coefficient Cmq + Cm_alpha-dot itself
    "magnus-moment",  # Magnus-moment coefficient Cnpa itself
    "drag",  # zero-yaw drag or axial force (CX0)
    "yaw-drag",  # axial force growing with the square of the yaw (CX2)
    "normal-force",  # normal force per angle of attack (CNa)
    "magnus-force",  # Magnus force (CYpa)
    "spin-damping",  # roll damping moment (Clp)
)


#: The coefficient a density variant reads: the relative change of density (or
#: dynamic pressure) per unit distance, 1/L.
DENSITY_GRADIENT = "rho_gradient"


def _frozen(mapping: Mapping | None) -> Mapping:
    return types.MappingProxyType(dict(mapping or {}))


def scaled_coefficients(vector_field: Callable, names: Iterable[str]) -> Callable:
    """A density variant for a model whose aerodynamic terms are all linear in the
    coefficients `names`: those coefficients are scaled by ``1 + rho_gradient * x``."""
    names = tuple(names)

    def variant(x, state, coef, inputs):
        scale = 1.0 + coef[DENSITY_GRADIENT] * x
        return vector_field(x, state, {**coef, **{n: coef[n] * scale for n in names}}, inputs)

    variant.__doc__ = f"The model with {', '.join(names)} scaled by 1 + {DENSITY_GRADIENT} x."
    return variant


@dataclasses.dataclass(frozen=True)
class Example:
    """A flight a model fits from its own starting values (`Model.example`).

    `values` gives every coefficient and initial condition by base name (held ones
    may be left out); the rest are `freeflight.synthesize`'s arguments: station count
    and `length` (from `first`), known `constants` and `profiles`, and the Gaussian
    measurement `noise` (the channels' units; one number, or ``{channel: sd}``).
    """

    values: Mapping[str, float]
    stations: int = 24
    length: float = 200.0
    first: float = 0.0
    constants: Mapping[str, float] = dataclasses.field(default_factory=dict)
    profiles: Mapping[str, object] = dataclasses.field(default_factory=dict)
    noise: float | Mapping[str, float] = 0.1


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """An equation of motion with the names that tie it to data and parameters.

    **Arguments:**

    - `name`: catalog name, e.g. ``"pitch-cubic"``.
    - `states`: names of the integrated states, in order. The initial condition of
      state ``s`` is the unknown ``s0`` (unless `initial` says otherwise).
    - `coefficients`: names of the constant coefficients of the vector field.
    - `vector_field`: ``f(x, state, coef, inputs) -> {state: derivative}``, pure JAX;
      ``state``, ``coef`` and ``inputs`` are dicts of scalars; derivatives are with
      respect to distance ``x``.
    - `channels`: the measured channels. Either a mapping ``{channel: state}`` (the
      channel is that state), or a sequence of channel names when `observe` computes
      them.
    - `observe`: optional ``g(x, state, coef, inputs) -> {channel: value}`` for
      channels that are functions of the state (default: pick the mapped states).
    - `constants`: names of known per-flight constants (columns constant within a
      flight, e.g. ``Ix_Iy``).
    - `profiles`: names of known inputs that vary along the path (e.g. ``density``),
      interpolated along ``x`` with a cubic spline.
    - `held`: optional coefficients and the value they are held at unless a fit frees
      them (e.g. a Magnus term held at 0).
    - `roles`: ``{coefficient: role}``, one of `ROLES`; lets diagnosis and conversion
      find the static moment, damping, trim, ... of any model.
    - `start`: optional ``start(model, flights, fixed) -> {name: value}`` (or a list
      of such candidates) giving starting values from the data (names as in a fit,
      shared or ``name[flight]``); the fitter starts from the candidate closest to
      the data.
    - `batch_start`: optional ``batch_start(model, x, measured, fixed) -> [{base:
      (B,) values}]``: start candidates for B flights at once, each fitted alone,
      at common stations `x` ``(S,)`` with every channel measured (``measured``:
      ``{channel: (B, S)}``; ``fixed``: ``{base: (B,)}``); `fit_batch` uses it
      instead of calling `start` per flight. NaN marks an unusable value.
    - `density_variant`: optional vector field of the same signature that also reads
      ``coef["rho_gradient"]`` (`DENSITY_GRADIENT`, 1/L), scaling the aerodynamic
      terms by ``1 + rho_gradient * x`` and leaving inertial ones alone, equal to
      `vector_field` at 0; diagnosis tries it when the data carry no density
      profile (`scaled_coefficients` builds one when the aerodynamic terms are all
      linear in some coefficients).
    - `example`: optional `Example`, a flight this model fits from its own start.
    - `units`: ``{parameter: unit string}`` for reports, e.g. ``{"C3": "1/ft^2"}``.
    - `description`: one paragraph for ``freeflight models`` and the docs.
    - `unbounded`: states that may legitimately grow without bound (e.g. a roll
      angle integrated from a roll rate); the integrator's blow-up check ignores them.
    - `initial`: optional ``initial(ic, coef, inputs) -> {state: value}``, the state
      at x = 0 from the initial-condition unknowns ``ic`` named by
      `initial_names` (pure JAX, like the vector field; ``inputs`` holds the
      constants). For states that are not themselves good unknowns, e.g. a unit
      vector (`six-dof`'s body axis, from two angles). Without it the unknowns
      are the states' initial values ``s0``.
    - `initial_names`: the names of those unknowns (only with `initial`).
    - `optional`: channels a file may lack as columns (they are added as not
      measured); any value of any channel may be missing at a station. A flight
      with no value at all in a channel is still refused (`Problem` checks each
      channel), so today an optional channel must be measured somewhere in every
      flight: a known gap, docs/range.md.
    - `mach_laws`: optional ``mach_laws(coef, mach) -> {coefficient: (values,
      unknowns)}``, coefficients as functions of Mach number (with ``coef`` None:
      ``{coefficient: (label, unknowns)}``); the report draws them with their bands
      (`freeflight._curves.mach_curves`; the range models).
    - `length_unit`: the unit of ``x`` where the model fixes it (``"m"`` for the SI
      range models), for labels; None where it is the data's (ft or m).
    - `mach_variant`: optional ``mach_variant(coefficient, reference) -> Model``:
      this model with `coefficient` changing linearly with Mach number about the
      `reference` Mach number, its slope a new unknown ``<coefficient>_M`` (equal to
      this model at slope 0); diagnosis tries it across shots launched at different
      speeds (`six-dof`, `point-mass`).
    - `check_data`: optional ``check_data(model, flight)`` raising a one-line
      `DataError` (naming the flight and station) for data the model cannot mean,
      e.g. times of arrival that decrease down the range.
    - `periodic`: ``{channel: period}`` for channels measured modulo a period (a
      roll angle read from painted pins, 0-360 deg): the fit compares each measured
      value with the model's value shifted by whole periods to the nearest one
      (`freeflight._evaluate.nearest`); `synthesize` wraps such channels into
      ``[-period/2, period/2)``.

    The functions are traced once when the model is built (`jax.eval_shape` on
    scalar placeholders: no compilation, a few milliseconds): `vector_field`, `observe` and `density_variant` (whose ``coef`` also
    holds ``rho_gradient``) must read only the model's states, coefficients and
    inputs, return a dict of real scalars keyed by exactly the states (channels for
    `observe`), and use jax.numpy rather than ``float()``, ``if`` or ``np.*`` on the
    traced values (``jnp.where`` and ``jax.lax`` branch fine). A mistake raises a
    one-line `ModelError` naming the model, the function and the offending name,
    here rather than deep inside a fit.
    """

    name: str
    states: tuple[str, ...]
    coefficients: tuple[str, ...]
    vector_field: VectorField
    channels: Mapping[str, str] | tuple[str, ...]
    observe: Observation | None = None
    constants: tuple[str, ...] = ()
    profiles: tuple[str, ...] = ()
    held: Mapping[str, float] = dataclasses.field(default_factory=dict)
    roles: Mapping[str, str] = dataclasses.field(default_factory=dict)
    start: Callable | None = None
    units: Mapping[str, str] = dataclasses.field(default_factory=dict)
    description: str = ""
    unbounded: tuple[str, ...] = ()
    batch_start: Callable | None = None
    density_variant: Callable | None = None
    example: Example | None = None
    initial: Callable | None = None
    initial_names: tuple[str, ...] = ()
    optional: tuple[str, ...] = ()
    check_data: Callable | None = None
    mach_variant: Callable | None = None
    length_unit: str | None = None
    mach_laws: Callable | None = None
    periodic: Mapping[str, float] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("states", tuple(self.states))
        set_("coefficients", tuple(self.coefficients))
        set_("constants", tuple(self.constants))
        set_("profiles", tuple(self.profiles))
        set_("unbounded", tuple(self.unbounded))
        set_("initial_names", tuple(self.initial_names))
        set_("optional", tuple(self.optional))
        if isinstance(self.channels, Mapping):
            set_("channels", _frozen(self.channels))
        else:
            set_("channels", tuple(self.channels))
        set_("held", _frozen({k: float(v) for k, v in dict(self.held).items()}))
        set_("roles", _frozen(self.roles))
        set_("units", _frozen(self.units))
        set_("periodic", _frozen({k: float(v) for k, v in dict(self.periodic).items()}))
        self._validate()
        if not _CATALOG_IMPORT:
            check_functions(self)

    def _validate(self):
        where = f"model {self.name!r}"
        if not self.states:
            raise ModelError(f"{where}: no states")
        names = self.states + self.coefficients + self.constants + self.profiles
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            raise ModelError(f"{where}: names used twice: {', '.join(duplicated)}")
        clash = set(self.coefficients) & set(self.initial_conditions)
        if clash:
            raise ModelError(f"{where}: coefficient names clash with initial conditions: {sorted(clash)}")
        for name in names:
            if not name.isidentifier():
                raise ModelError(f"{where}: {name!r} is not a valid name (letters, digits, underscore)")
        if (self.initial is None) != (not self.initial_names):
            raise ModelError(f"{where}: initial and initial_names go together (the state at x = 0 and the "
                             "names of the unknowns it is made of)")
        if not self.channels:
            raise ModelError(f"{where}: no measured channels")
        if isinstance(self.channels, Mapping):
            for channel, state in self.channels.items():
                if state not in self.states:
                    raise ModelError(f"{where}: channel {channel!r} refers to unknown state {state!r}")
        elif self.observe is None:
            raise ModelError(f"{where}: channels given as names need an observe function")
        for channel in self.optional:
            if channel not in self.channel_names:
                raise ModelError(f"{where}: optional channel {channel!r} is not a channel")
        for channel, period in self.periodic.items():
            if channel not in self.channel_names or not period > 0:
                raise ModelError(f"{where}: periodic channel {channel!r} must be a channel with a positive period, "
                                 f"got {period:g}")
        for state in self.unbounded:
            if state not in self.states:
                raise ModelError(f"{where}: unbounded state {state!r} is not a state")
        for coefficient in self.held:
            if coefficient not in self.coefficients:
                raise ModelError(f"{where}: held coefficient {coefficient!r} is not a coefficient")
        for coefficient, role in self.roles.items():
            if coefficient not in self.coefficients:
                raise ModelError(f"{where}: role given for unknown coefficient {coefficient!r}")
            if role not in ROLES:
                raise ModelError(f"{where}: unknown role {role!r} for {coefficient!r}; roles: {', '.join(ROLES)}")

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The measured channels, in order."""
        return tuple(self.channels)

    @property
    def initial_conditions(self) -> tuple[str, ...]:
        """Names of the initial-condition unknowns: `initial_names`, else ``s0`` for
        every state ``s``."""
        if self.initial is not None:
            return self.initial_names
        return tuple(f"{s}0" for s in self.states)

    def initial_state(self, initial, coefficients, constants):
        """The state vector at x = 0 (ordered as `states`) from the initial-condition
        unknowns `initial` (ordered as `initial_conditions`), `coefficients` and
        `constants` (vectors in the model's orders); JAX, differentiable."""
        if self.initial is None:
            return initial
        state = self.initial(dict(zip(self.initial_names, initial)), dict(zip(self.coefficients, coefficients)),
                             dict(zip(self.constants, constants)))
        return jnp.stack([jnp.asarray(state[s], dtype=initial.dtype) for s in self.states])

    @property
    def parameters(self) -> tuple[str, ...]:
        """Every unknown's base name: coefficients, then initial conditions."""
        return self.coefficients + self.initial_conditions

    @property
    def inputs(self) -> tuple[str, ...]:
        """Every known input the data must supply: constants, then profiles."""
        return self.constants + self.profiles

    def coefficient_with_role(self, role: str) -> str | None:
        """The first coefficient playing `role`, or None."""
        return next((c for c, r in self.roles.items() if r == role), None)

    def observation(self, x, state: dict, coef: dict, inputs: dict) -> dict:
        """The measured channels at one station, ``{channel: value}`` (degrees)."""
        if self.observe is not None:
            return self.observe(x, state, coef, inputs)
        return {channel: state[s] for channel, s in self.channels.items()}

    def replace(self, **changes) -> "Model":
        """A copy with some fields changed (models are immutable)."""
        return dataclasses.replace(self, **changes)

    def __repr__(self) -> str:
        return (
            f"Model({self.name!r}, states={self.states}, coefficients={self.coefficients}, "
            f"channels={self.channel_names}, inputs={self.inputs})"
        )


def check_vector_field_output(model: Model, derivatives: Mapping, *, function: str = "vector field") -> None:
    """Raise `ModelError` unless a vector field returned exactly the model's states
    (`function` names it in the message: ``"vector field"``, ``"density variant"``)."""
    _check_keys(model, function, derivatives, model.states, "state")


def _check_keys(model: Model, function: str, returned, expected: tuple[str, ...], kind: str) -> None:
    where = f"model {model.name!r}: {function}"
    if not isinstance(returned, Mapping):
        raise ModelError(f"{where} must return a dict {{{kind}: value}}, got {type(returned).__name__}")
    missing = [k for k in expected if k not in returned]
    extra = [k for k in returned if k not in expected]
    if missing or extra:
        detail = "; ".join(part for part in (
            f"missing: {', '.join(map(repr, missing))}" if missing else "",
            f"not a {kind}: {', '.join(map(repr, extra))}" if extra else "") if part)
        raise ModelError(f"{where} returned keys {sorted(map(str, returned))}, expected the {kind}s "
                         f"{list(expected)} ({detail})")


def _check_values(model: Model, function: str, returned: Mapping, expected: tuple[str, ...], kind: str) -> None:
    where = f"model {model.name!r}: {function}"
    for name in expected:
        value = returned[name]
        try:
            array = jnp.asarray(value)
        except (TypeError, ValueError):
            shown = repr(value)
            shown = shown if len(shown) <= 40 else shown[:37] + "..."
            raise ModelError(f"{where} returns {type(value).__name__} {shown} for {kind} {name!r}, "
                             "not a number") from None
        if array.shape != ():
            raise ModelError(f"{where} returns shape {tuple(array.shape)} for {kind} {name!r}, expected a scalar "
                             "(shape ())")
        if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)
                or array.dtype == jnp.bool_):
            raise ModelError(f"{where} returns dtype {array.dtype} for {kind} {name!r}, expected a real number")


class _UnknownName(KeyError):
    """A traced function read a name that its dict (``state``, ``coef``, ``inputs``) lacks."""

    def __init__(self, role: str, key):
        super().__init__(key)
        self.role, self.key = role, key


class _Names(dict):
    """The dict a traced function reads: a missing key raises `_UnknownName`, saying
    which dict was read (a ``KeyError``, so ``try: coef["M"] except KeyError`` still works)."""

    def __init__(self, role: str, values):
        super().__init__(values)
        self._role = role

    def __missing__(self, key):
        raise _UnknownName(self._role, key)


_TRACED_MISUSE = (
    jax.errors.ConcretizationTypeError,  # float(), bool(), if, math.* (TracerBoolConversionError is one)
    jax.errors.TracerArrayConversionError,  # np.* on a traced value
    jax.errors.TracerIntegerConversionError,  # int(), range(), indexing a list
)

_THIS_FILE = os.path.abspath(__file__)
_LIBRARIES = tuple(os.path.dirname(os.path.abspath(m.__file__)) + os.sep for m in (jax, np))


def _location(error: BaseException) -> str:
    """``file.py:12``: the innermost frame of the traceback outside JAX, NumPy and
    this module (the user's line); empty when there is none."""
    for frame in reversed(traceback.extract_tb(error.__traceback__)):
        path = os.path.abspath(frame.filename)
        if not (path.startswith(_LIBRARIES) or path == _THIS_FILE):
            return f"{os.path.basename(path)}:{frame.lineno}"
    return ""


def _at(error: BaseException) -> str:
    """`` (at file.py:12)``, or empty."""
    location = _location(error)
    return f" (at {location})" if location else ""


def _one_line(text: str, limit: int = 200) -> str:
    line = next((part.strip() for part in str(text).splitlines() if part.strip()), "")
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _names_of(model: Model, role: str, coefficients: tuple[str, ...]) -> tuple[str, tuple[str, ...]]:
    """``(what a name of that dict is, the valid names)`` for the message."""
    if role == "state":
        return "a state", model.states
    if role == "coef":
        return "a coefficient", coefficients
    return "a known input", model.inputs


def _describe_names(model: Model, role: str, names: tuple[str, ...]) -> str:
    label = {"state": "states", "coef": "coefficients", "inputs": "inputs"}[role]
    if role == "inputs":
        shown = [f"{n} (constant)" for n in model.constants] + [f"{n} (profile)" for n in model.profiles]
        return f"{label}: {', '.join(shown)}" if shown else f"{label}: none (declare constants= or profiles=)"
    return f"{label}: {', '.join(names)}"


def _unknown_name_message(model: Model, function: str, error: _UnknownName, coefficients: tuple[str, ...]) -> str:
    role, key = error.role, error.key
    what, names = _names_of(model, role, coefficients)
    message = f"model {model.name!r}: {function} reads {role}[{key!r}], which is not {what}"
    if isinstance(key, str):
        elsewhere = [label for label, group in (("a state", model.states), ("a coefficient", coefficients),
                                                ("a known input", model.inputs)) if key in group and label != what]
        close = difflib.get_close_matches(key, names, n=1)
        if elsewhere:
            message += f" (it is {elsewhere[0]})"
        elif close:
            message += f" (did you mean {close[0]!r}?)"
    return f"{message}; {_describe_names(model, role, names)}"


def _trace(model: Model, function: str, fn: Callable, coefficients: tuple[str, ...], expected: tuple[str, ...],
           kind: str, reads: tuple[str, ...] | None = None) -> None:
    """Trace ``fn(x, state, coef, inputs)`` once on scalar placeholders; raise a
    one-line `ModelError` for whatever goes wrong. `reads`: the names of its first
    dict (default the states; `initial` reads its unknowns and the constants)."""
    states = model.states if reads is None else reads
    inputs = model.inputs if reads is None else model.constants
    # float64 where x64 is on (the package turns it on), float32 otherwise: no warning either way.
    scalar = jax.ShapeDtypeStruct((), jax.dtypes.canonicalize_dtype(jnp.float64))
    leaves = (scalar,) * (len(states) + len(coefficients) + len(inputs))

    def traced(x, values):
        values = iter(values)
        state = _Names("state", {n: next(values) for n in states})
        coef = _Names("coef", {n: next(values) for n in coefficients})
        known = _Names("inputs", {n: next(values) for n in inputs})
        returned = fn(x, state, coef, known)
        _check_keys(model, function, returned, expected, kind)
        _check_values(model, function, returned, expected, kind)

    where = f"model {model.name!r}: {function}"
    try:
        jax.eval_shape(traced, scalar, leaves)
    except ModelError as error:
        raise ModelError(str(error)) from None
    except _UnknownName as error:
        raise ModelError(_unknown_name_message(model, function, error, coefficients) + _at(error)) from None
    except _TRACED_MISUSE as error:
        location = _location(error)
        raise ModelError(
            f"{where} uses a Python/NumPy operation on a traced value (float(), if, np.*); write it with "
            f"jax.numpy (jnp.where for branches) [{type(error).__name__}{' at ' + location if location else ''}]"
        ) from None
    except KeyError as error:  # a plain dict the function built, e.g. {**coef, ...}
        key = error.args[0] if error.args else None
        raise ModelError(
            f"{where} raised KeyError {key!r}{_at(error)}; states: {', '.join(states)}; "
            f"coefficients: {', '.join(coefficients)}; inputs: {', '.join(inputs) or 'none'}") from None
    except Exception as error:  # noqa: BLE001 - any other mistake, on one line
        raise ModelError(f"{where} raised {type(error).__name__}: {_one_line(error)}{_at(error)}") from None


#: True while freeflight imports its catalog (`freeflight.models`): its models are
#: not traced at import (a third of a second of every process), the tests trace them
#: (``tests/test_models_catalog.py``); a model a user builds is traced when built.
_CATALOG_IMPORT = False


def check_functions(model: Model) -> None:
    """Trace `model`'s vector field, observe and density variant once on scalar
    placeholders (`jax.eval_shape`: no compilation); raise a one-line `ModelError`
    naming the model, the function and what is wrong."""
    for field in ("vector_field", "observe", "density_variant"):
        fn = getattr(model, field)
        if not callable(fn) and not (fn is None and field != "vector_field"):
            raise ModelError(f"model {model.name!r}: {field} must be a function f(x, state, coef, inputs), "
                             f"got {type(fn).__name__}")
    _trace(model, "vector field", model.vector_field, model.coefficients, model.states, "state")
    if model.observe is not None:
        _trace(model, "observe", model.observe, model.coefficients, model.channel_names, "channel")
    if model.density_variant is not None:
        coefficients = model.coefficients + ((DENSITY_GRADIENT,) if DENSITY_GRADIENT not in model.coefficients else ())
        _trace(model, "density variant", model.density_variant, coefficients, model.states, "state")
    if model.initial is not None:
        _trace(model, "initial", lambda x, ic, coef, inputs: model.initial(ic, coef, inputs), model.coefficients,
               model.states, "state", reads=model.initial_names)


def channel_unit(model: Model, channel: str) -> str:
    """The unit of a measured channel: the model's unit for the channel, else the unit
    of the state it observes (``alpha0`` is in deg, so is ``alpha``), else the unit of
    the state of the same name (channels computed by ``observe``), else ''."""
    channels = model.channels
    state = channels.get(channel) if hasattr(channels, "get") else channel
    return model.units.get(channel) or model.units.get(f"{state}0") or model.units.get(f"{channel}0", "")
