"""Simulated flights in the form `fit` reads, and the catalog described for users.

- `synthesize`: flights of a catalog model at given coefficients and initial
  conditions, with Gaussian noise in the measured channels, the known constants as
  constant columns and the known profiles as columns at the stations. ``freeflight
  simulate`` writes its result with `write_flights`.
- `describe_models`: a Markdown table of every catalog model (``freeflight models``).

A profile is sampled at the stations and the motion is integrated through the
framework's spline of those samples, which is exactly the profile a fit of the
written data sees: synthesized data without noise are fitted to the integration
tolerance. (Before the first station the spline is continued by its first cubic.)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from . import _policy as policy
from . import models as catalog
from ._data import Flight, Flights
from ._errors import DataError, ParameterError, SimulationError
from ._interpolate import spline_coefficients
from ._parameters import parameter_value
from ._simulate import Integrator, simulate

#: The integration of synthetic truth (see `synthesize`'s ``integrator``).
EXACT = Integrator(rtol=1e-10, atol=1e-10)


def synthesize(
    model,
    values: Mapping[str, float],
    *,
    stations,
    length: float | None = None,
    flights: int = 1,
    noise: float | Mapping[str, float] = 0.0,
    seed: int = 0,
    constants: Mapping[str, float] | None = None,
    profiles: Mapping[str, object] | None = None,
    first: float = 0.0,
    per_flight: Mapping[str, Mapping[str, float]] | Sequence[Mapping[str, float]] | None = None,
    integrator: Integrator | None = None,
) -> Flights:
    """Simulated flights of `model`, ready for `write_flights` and `fit`.

    **Arguments:**

    - `model`: a `Model` or a catalog name.
    - `values`: every coefficient and initial condition by base name (``"C3"``,
      ``"alpha0"``; held coefficients default to their held value). Known constants
      (``Ix_Iy``) and a uniform profile (``density``) may be given here too, as the
      CLI's ``--set NAME=VALUE`` does.
    - `stations`: the number of stations, evenly spaced from `first` to `length`, or
      the stations themselves (increasing, >= 0).
    - `length`: the last station (unit of ``x``: ft or m); needed with a count.
    - `flights`: how many flights; they are named ``sim1``, ``sim2``, ...
    - `noise`: standard deviation of the Gaussian noise added to every measured
      channel (the channels' units: degrees for angles); 0 gives exact data. A
      mapping ``{channel: sd}`` gives each channel its own (channels left out: 0),
      e.g. a spark range's ``{"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1,
      "psi": 0.1}``.
      A periodic channel (`Model.periodic`, a roll angle) is then wrapped into
      ``[-period/2, period/2)``, as it is read.
    - `seed`: seed of the noise (`numpy.random.default_rng`); same seed, same data.
    - `constants`: known per-flight constants, ``{"Ix_Iy": 0.6}``.
    - `profiles`: known profiles, each a callable ``f(x) -> values``, ``(x_knots,
      values)`` (interpolated by the framework's cubic spline), an array of values at
      the stations, or a number (uniform).
    - `first`: the first station when `stations` is a count (default 0).
    - `per_flight`: values that differ per flight, ``{"sim2": {"alpha0": 3.0}}`` or a
      list of dicts (one per flight); coefficients, initial conditions, constants or
      uniform profiles.
    - `integrator`: solver and tolerances (default `EXACT`, rtol = atol = 1e-10:
      synthetic truth is integrated a hundred times more finely than a fit's default
      `Integrator()`, so the data carry no integration error a fit could mistake for
      an effect).

    **Returns:** `Flights` with, per flight, the channels, one constant column per
    known constant and one column per profile, at the stations.

    Raises `ParameterError` for missing or unknown values, `DataError` for a missing
    known input or an unusable profile (not covering the stations, or a density that
    is not positive), `SimulationError` if an integration fails.
    """
    model = catalog.get(model)
    count = _count(flights)
    if np.ndim(stations) == 0 and isinstance(stations, (int, float, np.integer, np.floating)) and stations > 0:
        policy.check_limit("max_stations", int(min(stations, 2**62)) * count, "stations x flights")
    x = _stations(stations, length, first)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ParameterError(f"seed must be a non-negative integer, not {seed!r}")
    names = [f"sim{i + 1}" for i in range(count)]
    overrides = _per_flight(per_flight, names)
    sd = _noise(noise, model)
    rng = np.random.default_rng(seed)
    integrator = integrator or EXACT
    out = []
    for name in names:
        given = {**dict(values), **overrides[name]}
        known_constants = dict(constants or {})
        known_profiles = dict(profiles or {})
        parameters = {}
        for key, value in given.items():
            if key in model.constants:
                known_constants[key] = value
            elif key in model.profiles:
                known_profiles[key] = value
            else:
                parameters[key] = value
        columns_constant = _constants(model, known_constants, name)
        columns_profile = {p: _sample(model, p, known_profiles, x, name) for p in model.profiles}
        try:
            motion = simulate(
                model, {k: _number(v, k) for k, v in parameters.items()}, x,
                constants=columns_constant,
                profiles={p: (x, v) for p, v in columns_profile.items()},
                integrator=integrator,
            )
        except SimulationError as error:  # name the flight and what it was given
            given_values = ", ".join(f"{k}={_number(v, k):g}" for k, v in parameters.items() if k in model.parameters)
            raise SimulationError(f"synthesize: flight {name} ({given_values}): {error}") from None
        columns = {c: motion[c] + (rng.normal(0.0, sd[c], x.size) if sd[c] > 0 else 0.0)
                   for c in model.channel_names}
        for channel, period in model.periodic.items():  # read modulo its period, as a range reads roll
            columns[channel] = (columns[channel] + period / 2) % period - period / 2
        columns.update({c: np.full(x.size, v) for c, v in columns_constant.items()})
        columns.update(columns_profile)
        out.append(Flight(name, x, columns))
    return Flights(out)


def _stations(stations, length, first) -> np.ndarray:
    if np.ndim(stations) == 0:
        try:
            count = int(stations)
        except (TypeError, ValueError):
            raise ParameterError(f"stations must be a count or an array of stations, got {stations!r}") from None
        if count != stations or count < 2:
            raise ParameterError(f"stations: need a whole number >= 2, got {stations!r}")
        if length is None:
            raise ParameterError("stations given as a count need the length (last station)")
        first, length = _number(first, "first"), _number(length, "length")
        if first < 0 or length <= first:
            raise ParameterError(f"need 0 <= first < length, got first={first:g}, length={length:g}")
        return np.linspace(first, length, count)
    x = np.asarray(stations, dtype=float)
    if x.ndim != 1 or x.size < 2 or not np.all(np.isfinite(x)) or x[0] < 0 or np.any(np.diff(x) <= 0):
        raise ParameterError("stations: need at least 2 finite, increasing values >= 0")
    if length is not None and not np.isclose(_number(length, "length"), x[-1]):
        raise ParameterError(f"length {length:g} differs from the last station {x[-1]:g}")
    return x


def _count(flights) -> int:
    if isinstance(flights, bool) or not isinstance(flights, (int, np.integer)) or flights < 1:
        raise ParameterError(f"flights: need a whole number >= 1, got {flights!r}")
    return int(flights)


def _noise(noise, model) -> dict[str, float]:
    """``{channel: sd}`` of `noise` (one number for every channel, or a mapping)."""
    if isinstance(noise, Mapping):
        unknown = sorted(set(noise) - set(model.channel_names))
        if unknown:
            raise ParameterError(f"noise: {', '.join(map(repr, unknown))} not a channel of {model.name!r}; "
                                 f"channels: {', '.join(model.channel_names)}")
        given = {c: _number(noise.get(c, 0.0), f"noise[{c}]") for c in model.channel_names}
    else:
        given = dict.fromkeys(model.channel_names, _number(noise, "noise"))
    for channel, sd in given.items():
        if sd < 0:
            raise ParameterError(f"noise: a standard deviation must be >= 0, got {sd:g} for {channel!r}")
    return given


def _number(value, name) -> float:
    """`value` of `name` as a finite float, read as every given value is
    (`parameter_value`), else `ParameterError`."""
    return parameter_value(value, f"value of {name!r}")


def _per_flight(per_flight, names) -> dict[str, dict]:
    if per_flight is None:
        return {n: {} for n in names}
    if isinstance(per_flight, Mapping):
        unknown = [k for k in per_flight if k not in names]
        if unknown:
            raise ParameterError(f"per_flight: no flight {unknown[0]!r}; flights: {', '.join(names)}")
        return {n: dict(per_flight.get(n, {})) for n in names}
    items = list(per_flight)
    if len(items) != len(names):
        raise ParameterError(f"per_flight: {len(items)} entries for {len(names)} flights")
    return {n: dict(item) for n, item in zip(names, items)}


def _constants(model, known, flight) -> dict[str, float]:
    missing = [c for c in model.constants if c not in known]
    if missing:
        raise DataError(f"flight {flight!r}: model {model.name!r} needs the known constant(s) "
                        f"{', '.join(missing)} (give constants={{...}} or set them)")
    unknown = [c for c in known if c not in model.constants]
    if unknown:
        raise ParameterError(f"model {model.name!r} has no known constant {unknown[0]!r}; "
                             f"constants: {', '.join(model.constants) or 'none'}")
    return {c: _number(known[c], c) for c in model.constants}


def _sample(model, name, known, x, flight) -> np.ndarray:
    """The profile `name` at the stations `x`, checked (DataError naming it)."""
    where = f"flight {flight!r}, profile {name!r}"
    if name not in known:
        raise DataError(f"{where}: model {model.name!r} needs this known profile (give profiles={{{name!r}: ...}})")
    given = known[name]
    if isinstance(given, Callable):
        values = np.asarray(given(x), dtype=float)
        values = np.broadcast_to(values, x.shape) if values.ndim == 0 else values
    elif isinstance(given, tuple) and len(given) == 2:
        knots, knot_values = (np.asarray(a, dtype=float) for a in given)
        if knots.ndim != 1 or knots.shape != knot_values.shape or knots.size < 2 or np.any(np.diff(knots) <= 0):
            raise DataError(f"{where}: (x, values) must be two arrays of equal length >= 2, x increasing")
        if knots[0] > x[0] or knots[-1] < x[-1]:
            raise DataError(f"{where} covers x = {knots[0]:g}..{knots[-1]:g} but the stations span "
                            f"{x[0]:g}..{x[-1]:g}")
        values = _evaluate(knots, knot_values, x)
    elif np.ndim(given) == 0:
        values = np.full(x.shape, _number(given, name))
    else:
        values = np.asarray(given, dtype=float)
    if values.shape != x.shape:
        raise DataError(f"{where}: {values.size} values for {x.size} stations")
    if not np.all(np.isfinite(values)):
        raise DataError(f"{where}: values must be finite")
    if name == "density" and np.any(values <= 0):
        raise DataError(f"{where}: must be positive (min {values.min():g})")
    return np.array(values, dtype=float)


def _evaluate(knots, values, x):
    """The framework's cubic spline through (knots, values), at `x` (NumPy)."""
    coefficients = spline_coefficients(knots, values)
    index = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, len(knots) - 2)
    dx = x - knots[index]
    a, b, c, d = coefficients[index].T
    return a + dx * (b + dx * (c + dx * d))


def describe_models() -> str:
    """A Markdown table of every catalog model: coefficients (held ones with their
    value), initial conditions, channels and known inputs; then each description
    with the parameters' units (L = the length unit of ``x``)."""
    lines = ["| model | coefficients | initial conditions | channels | known inputs |",
             "|---|---|---|---|---|"]
    for name in catalog.names():
        model = catalog.get(name)
        coefficients = ", ".join(
            f"{c} (held at {model.held[c]:g})" if c in model.held else c for c in model.coefficients)
        inputs = [f"{c} (constant)" for c in model.constants] + [f"{p} (profile)" for p in model.profiles]
        lines.append(f"| {name} | {coefficients} | {', '.join(model.initial_conditions)} | "
                     f"{', '.join(model.channel_names)} | {', '.join(inputs) or 'none'} |")
    lines.append("")
    for name in catalog.names():
        model = catalog.get(name)
        units = ", ".join(f"{p} [{model.units[p]}]" for p in model.parameters if p in model.units)
        lines.append(f"- **{name}**: {model.description}" + (f" Units: {units}." if units else ""))
    return "\n".join(lines)


__all__ = ["synthesize", "describe_models"]
