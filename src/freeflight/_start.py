"""Tools for starting values from the data, so that a fit needs no guess (the
paper's Appendix). Each model's own heuristic lives in its model file
(`freeflight.models`); these are the pieces they share:

- `default_start`: observed states from the first stations, others 0 (what every
  model gets for the unknowns its heuristic does not give);
- `fair`, `cumulative`: spline fairing of data rows (the paper's "hand fairing") and
  running integrals, for integral-equation starts such as Eq. A2;
- `carry_back`: a state carried from the first station back to x = 0 by RK4;
- `extrapolate_to_origin`: the value at x = 0 of the line through the first points;
- `oscillation_estimate`: a damped sinusoid fitted by search, common to all flights
  and per flight (`damped_sinusoids`: per flight, many at once);
- `matrix_pencil`, `mode_amplitudes`: exponents and amplitudes of a sum of exponentials;
- `continued`: a start refined by fits to growing leading parts of the path
  (continuation in x), for motions where a start good for the first cycles leads a
  fit of the whole path into a wrong minimum.

They take rows of flights where that is natural, so that vectorised batch starts
(`Model.batch_start`) use them too.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools

import numpy as np

from ._interpolate import spline_coefficients

#: The integrator of the fit whose start a model's heuristic is making (`integrating`;
#: None: the default), which `continued`'s fits integrate with.
_INTEGRATOR: contextvars.ContextVar = contextvars.ContextVar("freeflight_start_integrator", default=None)


@contextlib.contextmanager
def integrating(integrator):
    """Within it, `continued`'s fits integrate with `integrator`, as the fit whose start
    they make (`Problem.start_candidates` enters it around the model's heuristic): the
    same integration for the same path, and the last stage, whose unknowns are the
    fit's own, runs the fit's compiled corrections instead of compiling its own."""
    token = _INTEGRATOR.set(integrator)
    try:
        yield
    finally:
        _INTEGRATOR.reset(token)


def measured(flight, channel):
    values = flight.columns[channel]
    given = np.isfinite(values)
    return flight.x[given], values[given]


def fair(x, rows, fine=16):
    """A fine grid over [x0, x_end] and the spline fairing of every row of data on it.

    `rows` ``(B, S)`` are values at the common stations `x` ``(S,)``; returns the
    grid ``(G,)`` and the faired rows ``(B, G)``. One row (a single fit's flight)
    gets its own spline. Several rows are faired by one matrix ``(G, S)``, built
    from the splines of the S unit vectors (the spline is linear in the data), so
    the cost does not grow with B; the same numbers to rounding.
    """
    grid = np.concatenate([np.linspace(x[i], x[i + 1], fine, endpoint=False) for i in range(len(x) - 1)] + [x[-1:]])
    index = np.clip(np.searchsorted(x, grid, side="right") - 1, 0, len(x) - 2)
    dx = grid - x[index]

    def faired(y):
        a, b, c, d = spline_coefficients(x, y)[index].T
        return a + dx * (b + dx * (c + dx * d))

    if len(rows) > 1:
        return grid, rows @ _fairing(x.tobytes(), len(x), fine).T
    return grid, faired(rows[0])[None]


@functools.lru_cache(maxsize=16)
def _fairing(stations: bytes, count: int, fine: int) -> np.ndarray:
    """The fairing matrix ``(G, S)`` of `fair` at these stations (the splines of the S
    unit vectors; the spline is linear in the data), built once per set of stations:
    a batch's windows of flights share it."""
    x = np.frombuffer(stations, dtype=float, count=count)
    grid = np.concatenate([np.linspace(x[i], x[i + 1], fine, endpoint=False) for i in range(len(x) - 1)] + [x[-1:]])
    index = np.clip(np.searchsorted(x, grid, side="right") - 1, 0, len(x) - 2)
    dx = grid - x[index]
    columns = []
    for unit in np.eye(len(x)):
        a, b, c, d = spline_coefficients(x, unit)[index].T
        columns.append(a + dx * (b + dx * (c + dx * d)))
    matrix = np.stack(columns, axis=1)
    matrix.flags.writeable = False
    return matrix


def cumulative(grid, values):
    """Running trapezoidal integral from grid[0], along the last axis of `values`."""
    steps = 0.5 * (values[..., 1:] + values[..., :-1]) * np.diff(grid)
    return np.concatenate([np.zeros(values.shape[:-1] + (1,)), np.cumsum(steps, axis=-1)], axis=-1)




def extrapolate_to_origin(x, values, points=3):
    """The value at x = 0 of the line through the first few measured points.

    `values` ``(S,)`` at stations `x` gives a float; ``(B, S)``, rows at common
    stations, gives ``(B,)`` (one line per row).
    """
    values = np.asarray(values, dtype=float)
    n = min(points, len(x))
    x, first = np.asarray(x, dtype=float)[:n], values[..., :n]
    if n == 1 or x[0] == 0 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(first))):
        intercept = first[..., 0]
    else:
        # x scaled by a power of two near its largest value: the same intercept bit
        # for bit (polyfit normalises its columns), and no squares of x that
        # underflow (x ~ 1e-300) or overflow, which LAPACK reports on stderr.
        u = np.ldexp(x, -int(np.frexp(np.max(np.abs(x)))[1]))
        intercept = np.polyfit(u, first.T, 1)[1]
    return float(intercept) if intercept.ndim == 0 else np.array(intercept)


def check_finite(*arrays) -> None:
    """Raise `ValueError` when one of `arrays` holds a NaN or an infinity.

    A starting-value heuristic calls it before each of numpy's LAPACK routines
    (``lstsq``, ``svd``, ``qr``, ``solve``, ``eigvals``): on such input LAPACK prints
    ``On entry to DLASCL parameter number 4 had an illegal value`` to stderr before
    numpy raises, which no ``except`` takes back. The heuristics treat the
    `ValueError` as "no estimate" (absurd data, e.g. stations 1e-300 apart, whose
    splines overflow)."""
    for array in arrays:
        if not np.all(np.isfinite(array)):
            raise ValueError("non-finite values where a starting-value estimate needs numbers")


def default_start(model, flights, fixed):
    """Observed states from the first stations (extrapolated to x = 0), others 0."""
    start = {}
    for channel, state in (model.channels.items() if hasattr(model.channels, "items") else ()):
        present = [flight for flight in flights if channel in flight.columns]
        for x, rows, indices in common_stations(present, channel):
            for name, value in zip((present[i].name for i in indices), extrapolate_to_origin(x, rows)):
                start[f"{state}0[{name}]"] = float(value)
    return start


#: Fixed RK4 steps carrying a state from the first station back to x = 0. Measured
#: (Gemini coefficients, 10-20 deg, from 5-12 ft): 3e-5 deg from a 1,024-step
#: integration at 16 steps (1e-7 at 64), far finer than a starting value needs.
CARRY_BACK_STEPS = 16


def carry_back(model, coefficients: dict, state: dict, x_from, steps: int = CARRY_BACK_STEPS) -> dict:
    """Integrate `state` of a model without known inputs from `x_from` back to x = 0.

    **Arguments:**

    - `coefficients`: ``{name: value}``; `state`: ``{state name: value}`` at
      `x_from` (ft). A value is a number, or a ``(B,)`` array to carry B flights
      back together (the vector field must then work elementwise on arrays, as
      NumPy and `jax.numpy` expressions do); `x_from` likewise (one station per flight).

    **Returns:** the state at x = 0 by name: floats, or ``(B,)`` arrays; a flight
    whose integration overflows keeps its state at `x_from`.

    Classical RK4 with eager (uncompiled) calls of the vector field: the first
    station is close to x = 0 (a fraction of a period), where `CARRY_BACK_STEPS`
    steps are accurate to ~3e-5 deg. Under 1 ms for one flight or 128 together
    (`pitch-cubic`), with nothing to compile for a starting value.
    """
    x_from = np.asarray(x_from, dtype=float)
    if not np.any(x_from):
        return state
    coef = {c: float(v) if np.ndim(v) == 0 else np.asarray(v, dtype=float) for c, v in coefficients.items()}
    initial = np.stack(np.broadcast_arrays(*(np.asarray(state[s], dtype=float) for s in model.states), x_from)[:-1])
    h = -x_from / steps

    def rhs(x, y):
        d = model.vector_field(x, dict(zip(model.states, y)), coef, {})
        derivatives = np.empty_like(y)
        for i, s in enumerate(model.states):
            derivatives[i] = d[s]  # broadcasts a derivative that is the same for every flight
        return derivatives

    x, y = x_from if x_from.ndim else float(x_from), initial
    with np.errstate(over="ignore", invalid="ignore"):  # a poor candidate may overflow: checked below
        for _ in range(steps):
            k1 = rhs(x, y)
            k2 = rhs(x + h / 2, y + h / 2 * k1)
            k3 = rhs(x + h / 2, y + h / 2 * k2)
            k4 = rhs(x + h, y + h * k3)
            y, x = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), x + h
    y = np.where(np.all(np.isfinite(y), axis=0), y, initial)
    return {s: float(v) if v.ndim == 0 else v for s, v in zip(model.states, y)}


def common_stations(flights, channel, minimum: int = 1):
    """The flights grouped by their measured stations of `channel`, so that a
    heuristic runs once per group on rows of data, not once per flight:
    ``[(x (S,), rows (B, S), indices (B,))]``, with the flights' indices in
    `flights`, groups in the order of their first flight. Flights with fewer than
    `minimum` measured values are left out. A range programme whose shots share
    their stations is one group; flights with their own stations or gaps form
    groups of their own."""
    groups: dict = {}
    for i, flight in enumerate(flights):
        x, values = measured(flight, channel)
        if len(x) >= minimum:
            _, rows, indices = groups.setdefault(x.tobytes(), (x, [], []))
            rows.append(values)
            indices.append(i)
    return [(x, np.array(rows, dtype=float), np.array(indices)) for x, rows, indices in groups.values()]


#: Rows of data whose grid of squared errors (rows x frequencies x dampings) is held
#: at once by the oscillation search (64 x 400 x 41 floats: 8 MB an array).
GRID_ROWS = 64


def oscillation_estimate(flights, channel, *, frequencies=400, dampings=41):
    """Damped oscillations fitted by search, common to all flights and per flight.

    Each flight's channel is fitted by ``exp(-sigma x) (a cos(omega x) + b sin(omega x))``
    (linear least squares in a, b) on a grid of (omega, sigma), which works for
    sparse, unevenly spaced stations where a spectrum would not. Returns ``{"shared":
    (omega, sigma, {flight: (a, b)}), "flights": {flight: (omega, sigma, a, b)}}`` at
    the grid points of least squared error (refined once), or None when there is
    too little data (flights with fewer than 4 measured values are left out).

    400 frequencies put ~35 grid points within the frequency change that slips one
    cycle over the span; the refinement resolves a 20th of a grid step. Measured on
    the Gemini flights: the same frequencies as 1,500 to 2e-4 relative, 10x faster.
    Flights at common stations are searched together (`common_stations`, in blocks
    of `GRID_ROWS`), so many flights cost no per-flight host loop.
    """
    groups = common_stations(flights, channel, minimum=4)
    if not groups:
        return None
    span = max(x[-1] for x, _, _ in groups)
    spacing = min(np.median(np.diff(x)) for x, _, _ in groups)
    omegas = np.linspace(np.pi / span, np.pi / spacing, frequencies)
    sigmas = np.linspace(-2.0, 2.0, dampings) / span
    step = np.linspace(-1.0, 1.0, 41)
    d_omega, d_sigma = omegas[1] - omegas[0], sigmas[1] - sigmas[0]
    total, best = 0.0, []
    for x, rows, _ in groups:
        for start in range(0, len(rows), GRID_ROWS):
            chunk = rows[start: start + GRID_ROWS]
            error = np.sum(chunk**2, axis=1)[:, None, None] - _grid_gain(x, chunk, omegas, sigmas)
            total = total + error.sum(axis=0)
            best.append(np.argmin(error.reshape(len(chunk), -1), axis=1))
    i, j = np.unravel_index(np.argmin(total), total.shape)
    fine_omegas, fine_sigmas = omegas[i] + step * d_omega, sigmas[j] + step * d_sigma
    fine = sum(np.sum(rows**2) - _grid_gain(x, rows, fine_omegas, fine_sigmas).sum(axis=0) for x, rows, _ in groups)
    i, j = np.unravel_index(np.argmin(fine), fine.shape)
    shared = float(fine_omegas[i]), float(fine_sigmas[j])
    best, offset = np.concatenate(best), 0
    amplitudes, per_flight = {}, {}
    for x, rows, indices in groups:
        index, offset = best[offset: offset + len(rows)], offset + len(rows)
        own_omegas = omegas[index // dampings][:, None] + step * d_omega  # (B, 41)
        own_sigmas = sigmas[index % dampings][:, None] + step * d_sigma
        error, _, _ = _sinusoid_rows(x, rows, own_omegas, own_sigmas)
        k = np.argmin(error.reshape(len(rows), -1), axis=1)
        r = np.arange(len(rows))
        omega, sigma = own_omegas[r, k // len(step)], own_sigmas[r, k % len(step)]
        _, a, b = _sinusoid_rows(x, rows, omega[:, None], sigma[:, None])
        _, a_shared, b_shared = _sinusoid_rows(x, rows, np.full((len(rows), 1), shared[0]),
                                               np.full((len(rows), 1), shared[1]))
        for n, f in enumerate(indices):
            name = flights[f].name
            amplitudes[name] = float(a_shared[n, 0, 0]), float(b_shared[n, 0, 0])
            per_flight[name] = (float(omega[n]), float(sigma[n]), float(a[n, 0, 0]), float(b[n, 0, 0]))
    order = [f.name for f in flights if f.name in per_flight]
    return {"shared": (*shared, {n: amplitudes[n] for n in order}), "flights": {n: per_flight[n] for n in order}}


def _grid_gain(x, rows, omegas, sigmas):
    """What the best (a, b) of ``exp(-sigma x) (a cos(omega x) + b sin(omega x))``
    takes off the sum of squares of each of rows ``(B, n)`` at every point of one grid
    ``(W,) x (D,)`` shared by the rows: ``(B, W, D)``. On a shared grid only the
    projections of the data depend on the row: the gain is ``[cy sy] M^-1 [cy sy]^T``
    with the 2 x 2 matrix M of a grid point computed once for every row."""
    envelope = np.exp(-np.outer(sigmas, x))  # (D, n)
    phase = np.outer(omegas, x)  # (W, n)
    cos, sin = np.cos(phase), np.sin(phase)
    squared = (envelope**2).T
    cc, ss, cs = (cos * cos) @ squared, (sin * sin) @ squared, (cos * sin) @ squared  # (W, D)
    det = cc * ss - cs**2
    det = np.where(np.abs(det) > 1e-300, det, np.inf)
    weighted = (rows.T[:, :, None] * envelope.T[:, None, :]).reshape(len(x), -1)  # (n, B D)
    cy, sy = ((trig @ weighted).reshape(len(omegas), len(rows), -1).swapaxes(0, 1) for trig in (cos, sin))
    return (ss / det) * cy**2 - (2 * cs / det) * cy * sy + (cc / det) * sy**2  # (B, W, D)


def damped_sinusoids(x, rows, *, frequencies=200, dampings=21, fine=21):
    """`oscillation_estimate`'s per-flight fit for many flights at common stations, at
    once: ``(omega, sigma, a, b)``, each ``(B,)``, for `rows` ``(B, S)`` at `x`.

    A coarser grid than `oscillation_estimate`'s (200 x 21, refined once on 21 x 21:
    still ~17 frequencies within a one-cycle slip over the span; this is a start for
    the corrections of one flight among thousands, where the host's time per flight
    counts), searched by `_grid_gain` on the coarse grid. Measured: 0.1 ms per flight
    (0.5 ms on the single fit's grid with per-row normal equations).
    """
    x, rows = np.asarray(x, dtype=float), np.asarray(rows, dtype=float)
    span, spacing = x[-1], np.median(np.diff(x))
    omegas = np.linspace(np.pi / span, np.pi / spacing, frequencies)
    sigmas = np.linspace(-2.0, 2.0, dampings) / span
    gain = _grid_gain(x, rows, omegas, sigmas)
    index = np.argmax(gain.reshape(len(rows), -1), axis=1)
    best_omega, best_sigma = omegas[index // dampings], sigmas[index % dampings]
    step = np.linspace(-1.0, 1.0, fine)
    fine_omegas = best_omega[:, None] + step * (omegas[1] - omegas[0])
    fine_sigmas = best_sigma[:, None] + step * (sigmas[1] - sigmas[0])
    error, a, b = _sinusoid_rows(x, rows, fine_omegas, fine_sigmas)
    index = np.argmin(error.reshape(len(rows), -1), axis=1)
    i, j, r = index // fine, index % fine, np.arange(len(rows))
    return fine_omegas[r, i], fine_sigmas[r, j], a[r, i, j], b[r, i, j]


def _sinusoid_rows(x, rows, omegas, sigmas):
    """Squared error and amplitudes of the best (a, b) of rows ``(B, n)``, each on its
    own grid ``(B, W)``, ``(B, D)``: each ``(B, W, D)``.

    The normal equations' sums over stations separate into the oscillation (W, n)
    and the envelope (D, n) factors, so each is one (batched) matrix product, not a
    (W, D, n) array: e.g. sum_n (e cos)^2 = cos^2 @ (e^2)^T.
    """
    envelope = np.exp(-sigmas[..., None] * x)  # (B, D, n)
    phase = omegas[..., None] * x  # (B, W, n)
    cos, sin = np.cos(phase), np.sin(phase)
    squared = np.swapaxes(envelope**2, -1, -2)  # (B, n, D)
    cc, ss, cs = (cos * cos) @ squared, (sin * sin) @ squared, (cos * sin) @ squared
    weighted = np.swapaxes(rows[:, None, :] * envelope, -1, -2)  # (B, n, D)
    cy, sy = cos @ weighted, sin @ weighted
    det = cc * ss - cs**2
    det = np.where(np.abs(det) > 1e-300, det, np.inf)
    a, b = (ss * cy - cs * sy) / det, (cc * sy - cs * cy) / det
    error = np.sum(rows**2, axis=1)[:, None, None] - a * cy - b * sy
    return error, a, b


def matrix_pencil(x, signal, order):
    """Exponents ``s_k`` of ``signal(x) ~ sum c_k exp(s_k x)`` on a uniform grid `x`."""
    n = len(signal)
    pencil = max(order, n // 3)
    hankel = np.array([signal[i: i + pencil + 1] for i in range(n - pencil)])
    check_finite(hankel)
    _, _, vh = np.linalg.svd(hankel, full_matrices=False)
    v = vh[:order].T  # rows of vh span the windows (1, z, z^2, ...) of the modes
    z = np.linalg.eigvals(np.linalg.pinv(v[:-1]) @ v[1:])
    return np.log(z.astype(complex)) / (x[1] - x[0])


def mode_amplitudes(x, signal, exponents):
    basis = np.exp(np.outer(x, exponents))
    check_finite(basis, signal)
    amplitudes, *_ = np.linalg.lstsq(basis, signal, rcond=None)
    return amplitudes


def continued(model, flights, fixed, start: dict, stages) -> dict:
    """`start` refined by continuation along the path: for each stage ``(fraction,
    extra_fixed)``, a fit to the stations within the first `fraction` of every
    flight's path (the others masked, so every stage shares one shape), with the
    values of `extra_fixed` held besides `fixed`, from the previous stage's solution.

    A fit to the first cycles of an oscillation has no wrong minima a cycle away;
    each longer stage starts close enough to its own. Returns the last stage's
    values (per-flight names as the fit gives them), or `start` where a stage fails.
    Inner fits integrate as the fit whose start they make (`integrating`), skip the
    integration check and say nothing (the outer fit does both).
    """
    import warnings

    from ._data import Flights
    from ._errors import FreeflightError
    from ._fit import fit

    values = dict(start)
    if not all(hasattr(flight, "with_columns") for flight in flights):  # not flights of this package
        return start
    for fraction, extra in stages:
        held = {**fixed, **extra}
        parts = []
        for flight in flights:
            cutoff = flight.x[0] + fraction * (flight.x[-1] - flight.x[0])
            beyond = flight.x > cutoff
            parts.append(flight.with_columns(**{c: np.where(beyond, np.nan, flight.columns[c])
                                                for c in model.channel_names if c in flight.columns}))
        guess = {k: v for k, v in values.items() if k.split("[")[0] not in held}
        freed = tuple(k for k in model.held if k not in held)  # what the outer fit frees of the held ones
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = fit(model, Flights(parts), fix=held, free=freed, guess=guess, restart=False,
                             integrator=_INTEGRATOR.get(), check_integration=False)
        except (FreeflightError, ArithmeticError, ValueError, np.linalg.LinAlgError):
            return start
        if not result.converged:
            return start
        values = {**values, **{k: v for k, v in result.values.items() if k in result.free}}
    return values
