"""Candidate extensions: the `Extension` base class, its registry and the built-ins.

An extension proposes nested models: each `Candidate` contains the current fit, with
new unknowns that start at the values reproducing it (a freed cubic term at 0, a
flight's own C3 at the shared C3, a bias at 0). The search fits every candidate and
keeps one only if the data demand it (see `freeflight._diagnose.search`).

Built-ins, one small object each (the name is the finding's ``effect``):

- ``nonlinear-static`` / ``nonlinear-damping``: free a coefficient of role
  ``static-cubic`` / ``damping-cubic`` that is held or fixed at 0 (C4, C2 of
  ``pitch-cubic``; K3 of ``rolling-trim``);
- ``flight-specific``: one flight's own value of a shared coefficient of role
  ``static`` or ``damping`` (the paper's run 582), or of a range model's
  ``pitching-moment``, ``pitch-damping`` or ``drag`` (a damaged shot); target = the flight. With two
  flights only one of the two equivalent candidates is tried (target: the second);
- ``channel-bias``: a constant offset ``bias_<channel>`` of one measured channel,
  common to all flights (a misaligned reference); target = the channel;
- ``density-variation``: the aerodynamic terms scaled by ``1 + rho_gradient x`` when
  the data carry no density profile (models with a registered density variant);
- ``roll-acceleration``: free the roll-rate change (role ``roll-acceleration``, p1
  of ``rolling-trim``) held at 0;
- ``trim``: free the trim coefficients (role ``trim``) when all are fixed at 0;
- ``magnus``: free a Magnus coefficient (role ``magnus``) held at 0.
- ``mach-dependence``: a drag or pitching moment of a range model changing linearly
  with Mach number (`Model.mach_variant`), where the shots' launch Mach numbers span
  at least `MACH_SPREAD`;
- ``station-offset``: an offset of one channel at one station, common to every flight
  measured there (a station's survey or timing error), where the ``station`` residual
  check points at one (`checks.station_offset`).

Add one with `register` (see docs/diagnosis.md)::

    class PerFlightDamping(ff.Extension):
        name = "per-flight-damping"
        def candidates(self, result):
            return [ff.extensions.Candidate(per_flight=("C1",), label="C1 per flight")]
"""

from __future__ import annotations

import abc
import dataclasses
import math
import types
from collections.abc import Mapping

import numpy as np

from .._errors import ModelError
from .checks import STATION_FLIGHTS, station_offset
from .variants import GRADIENT, bias_name, density_variant, extended, own_start


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One nested extension of the current fit, as changes to its parameter choices.

    **Arguments** (all optional):

    - `target`: the flight or channel it concerns (reported), or None.
    - `free`: parameter names to free that the current fit holds (``Model.held``) or
      that the user fixed; they start at their current value (the null value).
    - `per_flight`: names such as ``"C3[run582]"`` giving one flight its own value
      of a shared coefficient (or ``"C3"``: every flight); they start at the shared value.
    - `model`: a replacement model that contains every parameter of the current one;
      its new coefficients start at `guess`, else their held value, else 0, and must
      reproduce the current model there.
    - `fix`: further ``{name: value}`` to hold.
    - `guess`: starting values for new unknowns, by name.
    - `label`: a short name for tables (``"C3[run582]"``).
    - `screened`: how many candidates this one was chosen from (a screen that
      proposes the best of N, e.g. the station with the largest offset of N): the
      correction for multiple tests counts N.
    """

    target: str | None = None
    free: tuple[str, ...] = ()
    per_flight: tuple[str, ...] = ()
    model: object | None = None
    fix: Mapping[str, float] = dataclasses.field(default_factory=dict)
    guess: Mapping[str, float] = dataclasses.field(default_factory=dict)
    label: str = ""
    screened: int = 1

    def __post_init__(self):
        object.__setattr__(self, "free", _names(self.free))
        object.__setattr__(self, "per_flight", _names(self.per_flight))
        object.__setattr__(self, "fix", types.MappingProxyType(dict(self.fix)))
        object.__setattr__(self, "guess", types.MappingProxyType(dict(self.guess)))


def _names(value) -> tuple[str, ...]:
    return (value,) if isinstance(value, str) else tuple(value)


class Extension(abc.ABC):
    """A kind of model extension that diagnosis can try.

    Subclass it (or build an instance) with:

    - `name`: the finding's ``effect``, e.g. ``"nonlinear-static"``;
    - `applies(problem) -> bool`: whether it can apply to a `Problem` at all
      (default: yes);
    - `candidates(result) -> list[Candidate]`: the nested extensions of the fit
      `result` (a `FitResult`) to try; empty when there is nothing left to try;
    - `describe(before, after, target) -> str`: the plain sentence naming the cause,
      from the fits before and after (default: the added values and the sd change).
    """

    name: str = ""
    description: str = ""

    def applies(self, problem) -> bool:
        return True

    @abc.abstractmethod
    def candidates(self, result) -> list[Candidate]:
        """The candidates to try from the fit `result`."""

    def describe(self, before, after, target) -> str:
        added = ", ".join(_value_text(after, n) for n in added_names(before, after))
        return f"adding {added} lowers the standard deviation from {before.sd:.4g} to {after.sd:.4g}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


# -- registry -----------------------------------------------------------------------------

_REGISTRY: dict[str, Extension] = {}


def register(extension: Extension, *, replace: bool = False) -> Extension:
    """Add `extension` to the registry under ``extension.name``; returns it."""
    if not isinstance(extension, Extension):
        raise ModelError(f"register: {extension!r} is not an Extension (subclass freeflight.Extension)")
    if not extension.name or not isinstance(extension.name, str):
        raise ModelError(f"register: {type(extension).__name__} needs a non-empty string name")
    if extension.name in _REGISTRY and not replace:
        raise ModelError(f"an extension named {extension.name!r} is already registered; pass replace=True")
    _REGISTRY[extension.name] = extension
    return extension


def unregister(name: str) -> None:
    """Remove the extension called `name` (no error if absent)."""
    _REGISTRY.pop(name, None)


def get(name: str | Extension) -> Extension:
    """The registered extension called `name` (an `Extension` is returned as it is)."""
    if isinstance(name, Extension):
        return name
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ModelError(f"unknown extension {name!r}; extensions: {', '.join(names())}") from None


def names() -> tuple[str, ...]:
    """Names of every registered extension, in registration order."""
    return tuple(_REGISTRY)


# -- helpers for extensions ---------------------------------------------------------------------


def added_names(before, after) -> tuple[str, ...]:
    """The free unknowns of `after` that `before` did not have."""
    old = set(before.free)
    return tuple(n for n in after.free if n not in old)


def held_at_zero(result, role: str) -> tuple[str, ...]:
    """Coefficients of `role` that `result` holds at 0 for every flight."""
    layout = result.problem.layout
    found = []
    for coefficient, r in result.model.roles.items():
        if r != role:
            continue
        resolved = [n for n in layout.names if layout.base[n] == coefficient]
        if resolved and all(n in layout.fixed and layout.fixed[n] == 0.0 for n in resolved):
            found.append(coefficient)
    return tuple(found)


def first_added(before, after):
    """``(name, value, stderr)`` of the first unknown `after` adds to `before`, or None."""
    added = [n for n in added_names(before, after) if n in after.parameters]
    if not added:
        return None
    return (added[0], *_estimate(after, added[0]))


def _estimate(after, name):
    p = after.parameters[name]
    return p.value, (p.stderr if p.stderr is not None else math.nan)


def _added_values(before, after) -> str:
    """The unknowns `after` added to `before`, with their values, as text."""
    return ", ".join(_value_text(after, n) for n in added_names(before, after) if n in after.parameters)


def _value_text(after, name) -> str:
    value, stderr = _estimate(after, name)
    unit = after.model.units.get(after.parameters[name].base, "")
    return f"{name} = {value:.4g} ± {stderr:.2g}{' ' + unit if unit else ''}"


def _difference(after, own: str, shared: str):
    """``own - shared`` and its standard error from the covariance."""
    free = list(after.free)
    difference = after.parameters[own].value - after.parameters[shared].value
    if own in free and shared in free:
        i, j = free.index(own), free.index(shared)
        c = after.covariance
        variance = c[i, i] + c[j, j] - 2 * c[i, j]
    elif own in free:
        variance = after.covariance[free.index(own), free.index(own)]
    else:
        variance = math.nan
    return difference, math.sqrt(variance) if variance >= 0 else math.nan


def _span(result) -> float:
    return max(float(f.x[-1]) for f in result.flights)


class _Release(Extension):
    """Free coefficients of one role that the current fit holds at 0, one at a time
    (or all together with ``together=True``)."""

    role: str = ""
    together: bool = False

    def applies(self, problem) -> bool:
        return any(r == self.role for r in problem.model.roles.values())

    def candidates(self, result):
        held = held_at_zero(result, self.role)
        if not held:
            return []
        if self.together:
            return [Candidate(free=held, label=", ".join(held))]
        return [Candidate(free=(c,), label=c) for c in held]

    def describe(self, before, after, target):
        added = first_added(before, after)
        text = self.story(after, added[0], added[1]) if added is not None else None
        return text if text is not None else super().describe(before, after, target)

    def story(self, after, name: str, value: float) -> str | None:
        """What the freed coefficient `name`, fitted as `value` in `after`, says about
        the flight; None: the generic text of `Extension.describe`."""
        return None


class NonlinearStatic(_Release):
    name = "nonlinear-static"
    role = "static-cubic"
    description = "free a cubic static-moment term held at 0"

    def story(self, after, name, value):
        linear = after.model.coefficient_with_role("static")
        story = ""
        if linear is not None:
            slope = after.values_of(after.flights.names[0])[linear]
            if slope > 0:
                softer = value < 0
                story = (f": the restoring moment {'weakens' if softer else 'stiffens'} at large angles, so the "
                         f"oscillation period {'grows' if softer else 'shrinks'} with amplitude")
        return f"the static moment is nonlinear in the angle, {_value_text(after, name)}{story}"


class NonlinearDamping(_Release):
    name = "nonlinear-damping"
    role = "damping-cubic"
    description = "free a cubic damping term held at 0"

    def story(self, after, name, value):
        return (f"the damping depends on the amplitude, {_value_text(after, name)}: large angles are damped "
                f"{'more' if value > 0 else 'less'} than small ones")


class RollAcceleration(_Release):
    name = "roll-acceleration"
    role = "roll-acceleration"
    description = "let the roll rate change linearly along the path"

    def story(self, after, name, value):
        rate = after.model.coefficient_with_role("roll-rate")
        if rate is None:
            return None
        p0 = after.values_of(after.flights.names[0])[rate]
        span = _span(after)
        change = 100 * value * span / p0 if p0 else math.nan
        return (f"the roll rate changes along the path, {_value_text(after, name)}: from {p0:.4g} at x = 0 to "
                f"{p0 + value * span:.4g} at x = {span:g} ({change:+.1f}%)")


class Trim(_Release):
    name = "trim"
    role = "trim"
    together = True
    description = "free the trim terms fixed at 0"

    def describe(self, before, after, target):
        values = _added_values(before, after)
        return f"the body is trimmed: a trim moment the model held at 0 is present ({values})"


class Magnus(_Release):
    name = "magnus"
    role = "magnus"
    description = "free a Magnus moment held at 0"

    def describe(self, before, after, target):
        values = _added_values(before, after)
        return f"a Magnus moment (proportional to spin times angle) is present, {values}"


class FlightSpecific(Extension):
    name = "flight-specific"
    description = "give one flight its own static or damping coefficient (or drag, for a range's shots)"
    roles = ("static", "damping", "pitching-moment", "pitch-damping", "drag")

    def applies(self, problem) -> bool:
        return len(problem.flights) >= 2 and any(r in self.roles for r in problem.model.roles.values())

    def candidates(self, result):
        layout = result.problem.layout
        flights = result.flights.names
        if len(flights) < 2:
            return []
        # With two flights, "A differs" and "B differs" are the same model: try one.
        targets = flights[1:] if len(flights) == 2 else flights
        found = []
        for role in self.roles:
            for coefficient, r in result.model.roles.items():
                if r != role or coefficient not in layout.free:
                    continue
                for flight in targets:
                    if layout.name_used(coefficient, flight) == coefficient:
                        found.append(Candidate(target=flight, per_flight=(f"{coefficient}[{flight}]",),
                                               label=f"{coefficient}[{flight}]"))
        return found

    def describe(self, before, after, target):
        added = [n for n in added_names(before, after) if n in after.parameters]
        if not added:
            return super().describe(before, after, target)
        own = added[0]
        base = after.parameters[own].base
        others = [f for f in after.flights.names if after.problem.layout.name_used(base, f) != own]
        shared = after.problem.layout.name_used(base, others[0]) if others else None
        if shared is None:
            return super().describe(before, after, target)
        difference, stderr = _difference(after, own, shared)
        reference = after.parameters[shared].value
        role = after.model.roles.get(base)
        than = f"flight {others[0]}" if len(others) == 1 else "the other flights"
        relative = 100 * difference / abs(reference) if reference else math.nan
        spread = 100 * stderr / abs(reference) if reference else math.nan
        bigger = "larger" if difference > 0 else "smaller"
        if role == "static" and reference > 0:
            return (f"{target} oscillates at a {'higher' if difference > 0 else 'lower'} frequency than {than}: "
                    f"its static moment {base} is {abs(relative):.2g}% ± {spread:.2g}% {bigger} "
                    f"({after.parameters[own].value:.4g} against {reference:.4g})")
        if role == "damping":
            return (f"{target} is damped {'more' if difference > 0 else 'less'} than {than}: its damping "
                    f"coefficient {base} is {after.parameters[own].value:.4g} against {reference:.4g} "
                    f"({relative:+.2g}% ± {spread:.2g}%)")
        return (f"{target} differs from {than} in {base}: {after.parameters[own].value:.4g} against "
                f"{reference:.4g} ({relative:+.2g}% ± {spread:.2g}%)")


class ChannelBias(Extension):
    name = "channel-bias"
    description = "a constant offset of one measured channel, common to all flights"

    def applies(self, problem) -> bool:
        coefficients = extended(problem.model).coefficients
        return any(bias_name(c) in coefficients for c in problem.model.channel_names)

    def candidates(self, result):
        model = extended(result.model)
        layout = result.problem.layout
        found = []
        for channel in result.model.channel_names:
            bias = bias_name(channel)
            if bias in model.coefficients and bias not in layout.free:
                found.append(Candidate(target=channel, model=model, free=(bias,), label=bias))
        return found

    def describe(self, before, after, target):
        bias = bias_name(target)
        if bias not in after.parameters:
            return super().describe(before, after, target)
        value, stderr = _estimate(after, bias)
        unit = after.model.units.get(bias, "")
        return (f"the {target} channel is offset by {value:+.3g} ± {stderr:.2g}{' ' + unit if unit else ''}: "
                f"a misaligned reference or a zero error of the {target} measurement")


class DensityVariation(Extension):
    name = "density-variation"
    description = "aerodynamic terms scaled by a density ratio 1 + g x along the path"

    def applies(self, problem) -> bool:
        if density_variant(problem.model) is None:
            return False
        return not any("density" in f.columns for f in problem.flights)

    def candidates(self, result):
        model = extended(result.model)
        if GRADIENT not in model.coefficients or GRADIENT in result.problem.layout.free:
            return []
        return [Candidate(model=model, free=(GRADIENT,), label=GRADIENT)]

    def describe(self, before, after, target):
        if GRADIENT not in after.parameters:
            return super().describe(before, after, target)
        value, stderr = _estimate(after, GRADIENT)
        span = _span(after)
        return (f"the aerodynamic moments {'fall' if value < 0 else 'grow'} along the path by "
                f"{abs(100 * value * span):.2g}% ± {100 * stderr * span:.2g}% from x = 0 to x = {span:g} "
                f"({GRADIENT} = {value:.3g} ± {stderr:.2g} per unit distance): a density or speed change along "
                "the range that the data carry no profile of")


class StationOffset(Extension):
    name = "station-offset"
    description = "an offset of one channel at one station, common to every flight (a station's survey or timing error)"

    def applies(self, problem) -> bool:
        return len(problem.flights) >= STATION_FLIGHTS

    def candidates(self, result):
        channels = result.model.channel_names
        found = []
        for channel in channels:
            check = station_offset(result, channel)
            if check is None or check[2] >= STATION_CANDIDATE_P / len(channels):
                continue
            x, mean = check[4], check[5]
            model, name = station_offset_model(result.model, channel, x)
            if name in result.problem.layout.free:
                continue
            found.append(Candidate(target=channel, model=model, free=(name,), guess={name: mean},
                                   label=f"{channel} at x = {x:.4g}", screened=check[6]))
        return found

    def describe(self, before, after, target):
        added = first_added(before, after)
        if added is None:
            return super().describe(before, after, target)
        name, value, stderr = added
        x = _STATION_OF[name]
        unit = after.model.units.get(name, "")
        return (f"station x = {x:.4g} puts an offset of {value:+.3g} ± {stderr:.2g}{' ' + unit if unit else ''} on "
                f"{target} of every flight measured there: a survey or timing error of that station")


class MachDependence(Extension):
    name = "mach-dependence"
    description = "a drag or pitching moment that changes with Mach number across shots launched at different speeds"
    roles = ("drag", "pitching-moment")

    def applies(self, problem) -> bool:
        return problem.model.mach_variant is not None and "sound_speed" in problem.model.constants

    def candidates(self, result):
        model = result.model
        if model.mach_variant is None:
            return []
        machs = _launch_machs(result)
        if len(machs) < 2 or np.ptp(machs) < MACH_SPREAD:
            return []
        reference = round(float(np.mean(machs)), 2)
        found = []
        for coefficient, role in model.roles.items():
            if role not in self.roles or coefficient not in result.problem.layout.free:
                continue
            variant = _mach_variant(model, coefficient, reference)
            slope = f"{coefficient}_M"
            if slope not in variant.coefficients or slope in model.coefficients:
                continue
            found.append(Candidate(target=coefficient, model=variant, guess={slope: 0.0}, label=slope))
        return found

    def describe(self, before, after, target):
        added = first_added(before, after)
        if added is None:
            return super().describe(before, after, target)
        _, value, stderr = added
        machs = _launch_machs(after)
        base = after.parameters[target].value
        reference = _MACH_REFERENCE.get(after.model, math.nan)
        low, high = float(np.min(machs)), float(np.max(machs))
        return (f"{target} changes with Mach number: {value:+.3g} ± {stderr:.2g} per unit Mach about Mach "
                f"{reference:g} ({target} = {base + value * (low - reference):.4g} at Mach {low:.3g}, "
                f"{base + value * (high - reference):.4g} at Mach {high:.3g}, the shots' launch speeds); fit a Mach "
                f"law (`build({{'{target}': (knots in Mach)}})`) across the programme")


#: Launch Mach numbers of the shots must span at least this for `MachDependence` to try.
MACH_SPREAD = 0.1
_MACH_VARIANTS: dict = {}  # (model, coefficient, reference) -> variant: one compile each
_MACH_REFERENCE: dict = {}  # variant -> its reference Mach number


def _mach_variant(model, coefficient, reference):
    key = (model, coefficient, reference)
    if key not in _MACH_VARIANTS:
        _MACH_VARIANTS[key] = model.mach_variant(coefficient, reference)
        _MACH_REFERENCE[_MACH_VARIANTS[key]] = reference
    return _MACH_VARIANTS[key]


def _launch_machs(result):
    """Each shot's launch Mach number: its fitted ``u0`` over its ``sound_speed``."""
    machs = []
    for flight in result.flights:
        name = result.problem.layout.name_used("u0", flight.name)
        if name in result.parameters and "sound_speed" in flight.columns:
            machs.append(result.parameters[name].value / flight.constant("sound_speed"))
    return np.array(machs, dtype=float)


#: A channel's station check must reach p < this / (number of channels) before
#: `StationOffset` proposes a candidate (the rule then judges it as any other, its
#: Bonferroni count including every station looked at). Far below alpha because the
#: check reads fitted residuals, which can make a chance offset look stronger than
#: the raw data do: measured on white noise of four flights, a common offset of 3.4
#: standard errors of their mean at one of 24 stations (p = 0.017 over the stations,
#: raw) read 3.9 after the fit (p = 0.003) and passed the F-test. Real station
#: errors are gross: a late timer of 20 us at 1 us noise gives p ~ 1e-275.
STATION_CANDIDATE_P = 1e-4
_STATION_MODELS: dict = {}  # (model, channel, x) -> (model with the offset, its name): one compile each
_STATION_OF: dict = {}  # offset name -> station x


def station_offset_model(model, channel: str, x: float):
    """`model` with a coefficient, held at 0, added to `channel` at the station `x`
    alone: ``(model, coefficient name)``, built once per (model, channel, station)."""
    key = (model, channel, float(x))
    if key in _STATION_MODELS:
        return _STATION_MODELS[key]
    import jax.numpy as jnp

    taken = set(model.coefficients) | set(model.initial_conditions) | set(model.inputs) | set(model.states)
    index = 1
    while f"offset_{channel}_{index}" in taken:
        index += 1
    name = f"offset_{channel}_{index}"
    tolerance = 1e-9 * max(1.0, abs(float(x)))

    def observe(at, state, coef, inputs):
        observed = dict(model.observation(at, state, coef, inputs))
        observed[channel] = observed[channel] + jnp.where(jnp.abs(at - x) <= tolerance, coef[name], 0.0)
        return observed

    from .._model import channel_unit

    built = model.replace(
        name=f"{model.name}+{name}", coefficients=model.coefficients + (name,), channels=model.channel_names,
        observe=observe, held={**model.held, name: 0.0}, roles={**model.roles, name: "bias"},
        start=own_start(model), batch_start=None, density_variant=None,
        mach_variant=None, units={**model.units, name: channel_unit(model, channel)},
        description=f"{model.name} with {name}, an offset of {channel} at x = {x:g}. " + model.description)
    _STATION_MODELS[key] = (built, name)
    _STATION_OF[name] = float(x)
    return built, name


for _extension in (NonlinearStatic(), NonlinearDamping(), FlightSpecific(), ChannelBias(), DensityVariation(),
                   RollAcceleration(), Trim(), Magnus(), StationOffset(), MachDependence()):
    register(_extension)

