"""Starting values of `fit_batch`: the model's vectorised start (`Model.batch_start`)
for flights at common stations, else the single fit's candidates per flight."""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np

from .._errors import UnitsWarning
from .._noise import Noise
from .._problem import Problem
from .._start import extrapolate_to_origin
from .plan import _Plan


def _single_candidates(plan: _Plan, flight, fixed_row, guess_row) -> np.ndarray:
    """The candidate starts ``(K, p)`` that `freeflight.fit` would choose among for
    this one flight (`Problem.start_candidates`; ranked inside the batch solve)."""
    fix = {b: float(v) for b, v in zip(plan.fixed_bases, fixed_row)}
    free = [b for b in plan.free_bases if b in plan.model.held]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnitsWarning)
        problem = Problem.build(plan.model, [flight], fix=fix, free=free, integrator=plan.integrator,
                                noise=Noise("common", {}), interpolation=plan.interpolation)  # starts only
    guess = {b: v for b, v in zip(plan.free_bases, guess_row) if np.isfinite(v)}
    values = problem.start_candidates(guess)  # columns in the problem's order of its free names
    candidates = np.empty((len(values), len(plan.free_bases)))
    candidates[:, [plan.free_bases.index(problem.layout.base[n]) for n in problem.free]] = values
    return candidates


def _batched_starts(plan: _Plan, flights, rows, guess: np.ndarray):
    """``(candidates (len(rows), K, p), usable (len(rows),), counts (len(rows),))``
    for flights `rows` from the model's vectorised start (`Model.batch_start`), or
    None where it does not apply (no vectorised start, stations that differ). A
    flight with a value missing is not usable (its row is NaN): it gets the single
    fit's start, per flight. Each flight's candidates that
    the heuristic marks unusable (a NaN value) come last, past its count, and are
    never evaluated.

    Unknowns the heuristic leaves out (or marks NaN) take the single fit's defaults:
    an observed state's initial value from the first stations, a held coefficient
    its held value, else 0; a guess always wins. The batch solve starts each flight
    from the candidate that simulates closest to its data (as `Problem.starting_values`
    does).
    """
    model = plan.model
    if model.batch_start is None:
        return None
    group = [flights[i] for i in rows]
    x = group[0].x
    if len(x) < 3 or not all(f.n_stations == len(x) and np.array_equal(f.x, x) for f in group):
        return None
    channels = {c: np.stack([f.columns[c] for f in group]) for c in model.channel_names}
    # Every value measured (magnitudes beyond `LARGEST` never get here: `fit_batch`
    # does not fit such a flight).
    usable = np.all([np.all(np.isfinite(v), axis=1) for v in channels.values()], axis=0)
    if not usable.any():
        return None
    rows = np.asarray(rows)[usable]
    channels = {c: v[usable] for c, v in channels.items()}
    guess = guess[usable]
    fixed = {b: plan.fixed_values[rows, j] for j, b in enumerate(plan.fixed_bases)}
    try:
        with np.errstate(all="ignore"):
            candidates = list(model.batch_start(model, x, channels, fixed) or [])
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return None
    if not candidates:
        return None
    states = dict(model.channels) if isinstance(model.channels, Mapping) else {}
    observed = {f"{state}0": channel for channel, state in states.items()}
    defaults = {}
    for base in plan.free_bases:
        if base in observed:
            defaults[base] = extrapolate_to_origin(x, channels[observed[base]])
        else:
            defaults[base] = np.full(len(rows), model.held.get(base, 0.0))
    tables, sound = [], []
    for candidate in candidates:
        table = guess.copy()
        ok = np.ones(len(rows), bool)
        for j, base in enumerate(plan.free_bases):
            if base in candidate:
                fill = np.broadcast_to(np.asarray(candidate[base], dtype=float), (len(rows),))
                ok &= np.isfinite(fill) | np.isfinite(table[:, j])
            else:
                fill = defaults[base]
            table[:, j] = np.where(np.isfinite(table[:, j]), table[:, j], fill)
        tables.append(table)
        sound.append(ok)
    # Each flight's sound candidates first (a NaN value marks a candidate unusable for
    # that flight); a flight with none keeps the first, filled with the defaults.
    tables, sound = np.stack(tables, axis=1), np.stack(sound, axis=1)  # (B, K, p), (B, K)
    order = np.argsort(~sound, axis=1, kind="stable")
    tables = np.take_along_axis(tables, order[:, :, None], axis=1)
    counts = np.maximum(sound.sum(axis=1), 1)
    tables = np.where(np.isfinite(tables), tables, np.stack([defaults[b] for b in plan.free_bases], axis=1)[:, None])
    out = np.full((len(usable), len(candidates), len(plan.free_bases)), np.nan)
    out[usable] = tables
    count = np.zeros(len(usable), int)
    count[usable] = counts
    return out, usable, count
