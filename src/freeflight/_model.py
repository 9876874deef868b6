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
import types
from collections.abc import Callable, Iterable, Mapping
from typing import Any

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
    measurement `noise` (the channels' units).
    """

    values: Mapping[str, float]
    stations: int = 24
    length: float = 200.0
    first: float = 0.0
    constants: Mapping[str, float] = dataclasses.field(default_factory=dict)
    profiles: Mapping[str, object] = dataclasses.field(default_factory=dict)
    noise: float = 0.1


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """An equation of motion with the names that tie it to data and parameters.

    **Arguments:**

    - `name`: catalog name, e.g. ``"pitch-cubic"``.
    - `states`: names of the integrated states, in order. The initial condition of
      state ``s`` is the unknown ``s0``.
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

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("states", tuple(self.states))
        set_("coefficients", tuple(self.coefficients))
        set_("constants", tuple(self.constants))
        set_("profiles", tuple(self.profiles))
        set_("unbounded", tuple(self.unbounded))
        if isinstance(self.channels, Mapping):
            set_("channels", _frozen(self.channels))
        else:
            set_("channels", tuple(self.channels))
        set_("held", _frozen({k: float(v) for k, v in dict(self.held).items()}))
        set_("roles", _frozen(self.roles))
        set_("units", _frozen(self.units))
        self._validate()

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
        if not self.channels:
            raise ModelError(f"{where}: no measured channels")
        if isinstance(self.channels, Mapping):
            for channel, state in self.channels.items():
                if state not in self.states:
                    raise ModelError(f"{where}: channel {channel!r} refers to unknown state {state!r}")
        elif self.observe is None:
            raise ModelError(f"{where}: channels given as names need an observe function")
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
        """Names of the initial-condition unknowns: ``s0`` for every state ``s``."""
        return tuple(f"{s}0" for s in self.states)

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


def check_vector_field_output(model: Model, derivatives: Mapping) -> None:
    """Raise `ModelError` unless a vector field returned exactly the model's states."""
    if not isinstance(derivatives, Mapping):
        raise ModelError(f"model {model.name!r}: vector field must return a dict of derivatives, got {type(derivatives).__name__}")
    missing = [s for s in model.states if s not in derivatives]
    extra = [k for k in derivatives if k not in model.states]
    if missing or extra:
        raise ModelError(
            f"model {model.name!r}: vector field returned {sorted(derivatives)}, expected {list(model.states)}"
        )

