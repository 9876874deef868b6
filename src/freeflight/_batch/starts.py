"""Starting values of `fit_batch`: the single fit's heuristic per flight, or, for
`pitch-cubic` at common stations, its Eq. A2 candidates for all flights at once
(the integral columns, solves and carry-back of `freeflight._start`, on rows)."""

from __future__ import annotations

import warnings

import numpy as np

from .._errors import UnitsWarning
from .._problem import Problem
from .._start import a2_columns, carry_back, extrapolate_to_origin, pitch_cubic_start
from .plan import _Plan


def _single_candidates(plan: _Plan, flight, fixed_row, guess_row) -> np.ndarray:
    """The candidate starts ``(K, p)`` that `freeflight.fit` would choose among for
    this one flight (`Problem.start_candidates`; ranked inside the batch solve)."""
    fix = {b: float(v) for b, v in zip(plan.fixed_bases, fixed_row)}
    free = [b for b in plan.free_bases if b in plan.model.held]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnitsWarning)
        problem = Problem.build(plan.model, [flight], fix=fix, free=free, integrator=plan.integrator)
    guess = {b: v for b, v in zip(plan.free_bases, guess_row) if np.isfinite(v)}
    values = problem.start_candidates(guess)  # columns in the problem's order of its free names
    candidates = np.empty((len(values), len(plan.free_bases)))
    candidates[:, [plan.free_bases.index(problem.layout.base[n]) for n in problem.free]] = values
    return candidates


def _pitch_cubic_candidates(plan: _Plan, x, alpha, fixed: dict) -> list[dict]:
    """`_start.pitch_cubic_start`'s Eq. A2 candidates (full and linear) for many
    flights at common stations `x` with every alpha measured, vectorised.

    Returns ``[{base: (B,) values}]``; NaN where a candidate is unusable (C3 <= 0).
    """
    columns = a2_columns(x, alpha)  # (B, S) each
    candidates = [_eq_a2_batch(plan, x, alpha, columns, fixed)]
    if not {"C2", "C4"} <= set(fixed):
        linear = {**fixed, "C2": np.zeros(len(alpha)), "C4": np.zeros(len(alpha))}
        candidates.append(_eq_a2_batch(plan, x, alpha, columns, linear))
    return candidates


def _eq_a2_batch(plan, x, alpha, columns, fixed):
    """`_start._eq_a2` of every flight alone: its own C1..C4 (those not in `fixed`,
    ``{base: (B,)}``), alpha(x1) and K by QR, its state carried back to x = 0."""
    b = len(alpha)
    coefficients = ("C1", "C2", "C3", "C4")
    free = [c for c in coefficients if c not in fixed]
    known = sum((fixed[c][:, None] * columns[c] for c in coefficients if c in fixed), np.zeros_like(alpha))
    design = np.concatenate([np.ones((b, len(x), 1)), np.broadcast_to((x - x[0])[None, :, None], (b, len(x), 1)),
                             np.stack([columns[c] for c in free], axis=2)], axis=2)
    norms = np.linalg.norm(design, axis=1, keepdims=True)
    norms = np.where(norms > 0, norms, 1.0)
    q, rr = np.linalg.qr(design / norms)
    with np.errstate(all="ignore"):
        rhs = np.einsum("bsk,bs->bk", q, alpha - known)
        try:
            solution = np.linalg.solve(rr, rhs[..., None])[..., 0] / norms[:, 0, :]
        except np.linalg.LinAlgError:
            solution = np.stack([np.linalg.lstsq(r_, h_, rcond=None)[0] for r_, h_ in zip(rr, rhs)]) / norms[:, 0, :]
    values = {c: fixed.get(c, None) for c in coefficients}
    for k, c in enumerate(free):
        values[c] = solution[:, 2 + k]
    a1, k = solution[:, 0], solution[:, 1]
    usable = np.isfinite(solution).all(axis=1) & (values["C3"] > 0)
    da1 = k - values["C1"] * a1 - values["C2"] * a1**3 / 3
    state = carry_back(plan.model, {c: values[c] for c in coefficients}, {"alpha": a1, "dalpha": da1}, float(x[0]))
    out = {c: np.where(usable, values[c], np.nan) for c in coefficients if c not in fixed}
    out["alpha0"] = np.where(usable, state["alpha"], np.nan)
    out["dalpha0"] = np.where(usable, state["dalpha"], np.nan)
    return out


def _batched_starts(plan: _Plan, flights, rows, guess: np.ndarray) -> np.ndarray | None:
    """Candidate starts ``(len(rows), K, p)`` for flights `rows` without calling the
    model's heuristic per flight, or None when no vectorised heuristic applies.

    `pitch-cubic`: the Eq. A2 candidates vectorised; the batch solve starts each
    flight from the one that simulates closest to its data (as
    `Problem.starting_values` does; the single fit's third candidate, a frequency
    search, is left to the rescue round because it costs ~35 ms per flight).
    """
    model = plan.model
    if model.start is not pitch_cubic_start:
        return None
    group = [flights[i] for i in rows]
    x = group[0].x
    if not all(f.n_stations == len(x) and np.array_equal(f.x, x) for f in group):
        return None
    alpha = np.stack([f.columns["alpha"] for f in group])
    if not np.all(np.isfinite(alpha)) or len(x) < 3:
        return None
    fixed = {b: plan.fixed_values[rows, j] for j, b in enumerate(plan.fixed_bases)}
    candidates = _pitch_cubic_candidates(plan, x, alpha, fixed)
    defaults = {"alpha0": extrapolate_to_origin(x, alpha)}
    tables = []
    for candidate in candidates:
        table = guess.copy()
        for j, base in enumerate(plan.free_bases):
            fill = candidate.get(base)
            if fill is None:
                fill = defaults.get(base, np.full(len(rows), model.held.get(base, 0.0)))
            table[:, j] = np.where(np.isfinite(table[:, j]), table[:, j], fill)
            fallback = defaults.get(base, np.full(len(rows), model.held.get(base, 0.0)))
            table[:, j] = np.where(np.isfinite(table[:, j]), table[:, j], fallback)
        tables.append(table)
    return np.stack(tables, axis=1)
