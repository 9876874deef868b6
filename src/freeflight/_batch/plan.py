"""Host side of `fit_batch`: the layout every flight shares, guesses, checks, and
the flights stacked (padded to common sizes) into members of the corrections."""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from .._errors import DataError, ParameterError, UnitsWarning
from .._model import Model
from .._parameters import Layout, split_name
from .._evaluate import Member
from .._interpolate import resolve as resolve_interpolation
from .._problem import check_free
from .._simulate import FlightArrays, Integrator, stack_flights


@dataclasses.dataclass(frozen=True)
class _Plan:
    """The template layout shared by every flight, and per-flight fixed values."""

    model: Model
    layout: Layout  # of one flight called "flight"
    free_bases: tuple[str, ...]
    fixed_bases: tuple[str, ...]
    fixed_values: np.ndarray  # (N, q)
    integrator: Integrator
    interpolation: Mapping[str, str] = dataclasses.field(default_factory=dict)  # {profile: kind}


_TEMPLATE = "flight"


def _plan(model, n_flights, fix, free, integrator, interpolation=None) -> _Plan:
    fix = dict(fix or {})
    for name in fix:
        base, flight = split_name(name)
        if flight is not None:
            raise ParameterError(f"fix {name!r}: fit_batch fixes by base name; give an array of per-flight values")
    layout = Layout.build(model, (_TEMPLATE,), fix={k: 0.0 for k in fix}, free=free)
    check_free(layout)  # as `Problem.build`: nothing to fit is an error, not N empty fits
    free_bases = tuple(layout.base[n] for n in layout.free)
    fixed_bases = tuple(layout.base[n] for n in layout.fixed)
    columns = []
    for name, base in zip(layout.fixed, fixed_bases):
        value = fix.get(base, layout.fixed[name])
        columns.append(_per_flight_values(value, n_flights, f"fix {base!r}"))
    fixed_values = np.stack(columns, axis=1) if columns else np.zeros((n_flights, 0))
    return _Plan(model, layout, free_bases, fixed_bases, fixed_values, integrator or Integrator(),
                 resolve_interpolation(model, interpolation))


def _per_flight_values(value, n, what) -> np.ndarray:
    array = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if array is None or array.ndim > 1 or (array.ndim == 1 and array.size != n):
        raise ParameterError(f"{what}: expected a number or {n} per-flight values")
    if not np.all(np.isfinite(array)):
        raise ParameterError(f"{what}: values must be finite")
    return np.broadcast_to(array, (n,)).astype(float)


def _guess_table(guess, plan: _Plan, names: Sequence[str]) -> np.ndarray:
    """``(N, p)`` user guesses over the free unknowns (NaN = not guessed)."""
    n = len(names)
    table = np.full((n, len(plan.free_bases)), np.nan)
    if guess is None:
        return table
    if hasattr(guess, "columns") and hasattr(guess, "reindex"):  # a DataFrame indexed by flight
        frame = guess.reindex(list(names))
        guess = {c: frame[c].to_numpy(dtype=float) for c in frame.columns}
    position = {b: i for i, b in enumerate(plan.free_bases)}
    index = {name: i for i, name in enumerate(names)}
    bracketed = []
    for given, value in dict(guess).items():
        base, flight = split_name(given)
        if base not in plan.model.parameters:
            raise ParameterError(f"guess {given!r}: unknown parameter for model {plan.model.name!r}")
        if base in plan.fixed_bases:
            raise ParameterError(f"guess {given!r}: {base} is fixed")
        if base not in position:
            continue
        if flight is None:
            values = np.asarray(value, dtype=float)
            if values.ndim > 1 or (values.ndim == 1 and values.size != n):
                raise ParameterError(f"guess {given!r}: expected a number or {n} per-flight values")
            table[:, position[base]] = np.broadcast_to(values, (n,))
        else:
            if flight not in index:
                raise ParameterError(f"guess {given!r}: no flight {flight!r}")
            bracketed.append((index[flight], position[base], float(value)))
    for i, j, v in bracketed:  # a bracketed guess beats a base-name guess
        table[i, j] = v
    return table


def _stacked(plan: _Plan, flights, n_stations: int, n_knots: int) -> FlightArrays:
    """Every flight stacked (NumPy), padded to `n_stations` and `n_knots`."""
    return _pad_data(stack_flights(plan.model, flights, plan.interpolation, plan.integrator), n_stations, n_knots)


def _members(plan: _Plan, stacked: FlightArrays, candidates: np.ndarray, counts: np.ndarray,
             rows: np.ndarray) -> Member:
    """Members (one flight each; NumPy, leading axis len(rows)) for the flights
    `rows` of `stacked`, from `candidates` ``(len(rows), K, p)`` of which the first
    `counts` are real."""
    data = FlightArrays(*(np.asarray(a)[rows][:, None] for a in (stacked.x, stacked.measured, stacked.mask,
                                                                 stacked.constants, stacked.knots, stacked.splines,
                                                                 stacked.weight, stacked.breaks, stacked.tolerance)))
    n = len(rows)
    slots = (np.asarray(plan.layout.coefficient_slots), np.asarray(plan.layout.initial_slots))
    return Member(np.asarray(candidates, dtype=float), np.asarray(counts), np.asarray(plan.fixed_values[rows]),
                  np.broadcast_to(slots[0], (n,) + slots[0].shape), np.broadcast_to(slots[1], (n,) + slots[1].shape),
                  data)


def _pad_data(data: FlightArrays, n_stations: int, n_knots: int) -> FlightArrays:
    """Pad stations (repeating the last, unmeasured) and profile knots to common sizes."""
    x, measured, mask, weight = (np.asarray(a) for a in (data.x, data.measured, data.mask, data.weight))
    extra = n_stations - x.shape[1]
    if extra > 0:
        x = np.concatenate([x, np.repeat(x[:, -1:], extra, axis=1)], axis=1)
        padding = np.zeros(measured.shape[:1] + (extra,) + measured.shape[2:])
        measured, mask = (np.concatenate([a, padding], axis=1) for a in (measured, mask))
        weight = np.concatenate([weight, padding + 1.0], axis=1)
    knots, splines = np.asarray(data.knots), np.asarray(data.splines)
    extra = n_knots - knots.shape[2]
    if extra > 0:
        last = knots[:, :, -1:]
        knots = np.concatenate([knots, last + np.arange(1, extra + 1) * np.maximum(1.0, np.abs(last))], axis=2)
        a, b, c, d = np.moveaxis(splines[:, :, -1], -1, 0)
        h = knots[:, :, -1] - knots[:, :, -2]
        end = np.zeros(splines.shape[:2] + (extra, 4))
        end[..., 0] = (a + h * (b + h * (c + h * d)))[..., None]  # constant continuation, as `padded_spline`
        splines = np.concatenate([splines, end], axis=2)
    return FlightArrays(x, measured, mask, np.asarray(data.constants), knots, splines, weight, np.asarray(data.breaks),
                        np.asarray(data.tolerance))


def _check_flights(plan: _Plan, flights):
    """The per-flight checks of `Problem.build`, for every flight at once."""
    model, p = plan.model, len(plan.free_bases)
    for flight in flights:
        counts = []
        for channel in model.channel_names:
            if channel not in flight.columns:
                raise DataError(f"flight {flight.name!r}: model {model.name!r} needs the measured channel "
                                f"{channel!r}, which the data lacks (columns: {', '.join(flight.columns) or 'none'})")
            given = int(np.count_nonzero(np.isfinite(flight.columns[channel])))
            if given == 0:
                raise DataError(f"flight {flight.name!r}: channel {channel!r} is not measured at any station")
            counts.append(given)
        if sum(counts) <= p:
            raise DataError(f"flight {flight.name!r}: {sum(counts)} measured values for {p} unknowns: "
                            "need more stations than unknowns")
    for channel in model.channel_names:
        state = model.channels.get(channel) if isinstance(model.channels, Mapping) else None
        if model.units.get(f"{state}0") != "deg":
            continue
        largest = max(float(np.nanmax(np.abs(f.columns[channel]))) for f in flights)
        if 0 < largest < 1.0:
            warnings.warn(f"channel {channel!r}: every value is below 1 (largest {largest:.3g}); radians? "
                          f"model {model.name!r} expects degrees", UnitsWarning, stacklevel=3)
