"""Starting values from the data, so that a fit needs no guess (the paper's Appendix).

- `pitch_cubic_start`: the integral-equation linear least squares of Eq. A2. Twice
  integrating Eq. 2 from the first station x1 gives, at every station,

      alpha(x) = alpha(x1) + K (x - x1) - C1 I[alpha] - C2/3 I[alpha^3]
                 - C3 II[alpha] - C4 II[alpha^3],      K = alpha'(x1) + C1 alpha(x1) + C2 alpha(x1)^3 / 3

  with I, II the single and double integrals from x1. The data are faired with a
  cubic spline (the paper's "hand fairing") to form the integrals; the equations of
  all flights are solved together (shared C1..C4, per-flight alpha(x1), K), and the
  state at x1 is carried back to x = 0 with the fitted coefficients. The integral
  columns (`a2_columns`), the carry-back (`carry_back`) and `extrapolate_to_origin`
  take rows of flights, so `fit_batch`'s vectorised start uses them too.
- `oscillation_estimate`: a frequency/damping estimate (a damped sinusoid common to
  all flights, by search), the second candidate for `pitch-cubic`; the fitter keeps
  whichever candidate simulates closer to the data.
- `tricyclic_start`: a frequency/damping estimate. The complex angle xi = beta + i alpha
  of Eq. 9 obeys ``xi'' + (A1 + i P) xi' + A2 xi = -(A3 + i A4) exp(-i p x)`` with
  P = (Ix/Iy) p: a sum of two damped rotating modes and a trim mode at -p. A matrix
  pencil on the resampled data finds the three exponents; A1, A2, p, A3, A4 and the
  initial conditions follow in closed form.
"""

from __future__ import annotations

import functools

import numpy as np

from ._interpolate import spline_coefficients


def _measured(flight, channel):
    values = flight.columns[channel]
    given = np.isfinite(values)
    return flight.x[given], values[given]


def _fair(x, rows, fine=16):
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
        fairing = np.stack([faired(unit) for unit in np.eye(len(x))], axis=1)  # (G, S)
        return grid, rows @ fairing.T
    return grid, faired(rows[0])[None]


def _cumulative(grid, values):
    """Running trapezoidal integral from grid[0], along the last axis of `values`."""
    steps = 0.5 * (values[..., 1:] + values[..., :-1]) * np.diff(grid)
    return np.concatenate([np.zeros(values.shape[:-1] + (1,)), np.cumsum(steps, axis=-1)], axis=-1)


def a2_columns(x, alpha) -> dict:
    """The integral columns of Eq. A2 at the stations, for flights at common stations.

    **Arguments:**

    - `x`: ``(S,)`` increasing stations (ft), S >= 3.
    - `alpha`: ``(B, S)`` angles (deg) of B flights at `x`, every value measured.

    **Returns:** ``{"C1": -I[alpha], "C2": -I[alpha^3] / 3, "C3": -II[alpha],
    "C4": -II[alpha^3]}``, each ``(B, S)``: the multipliers of C1..C4 in Eq. A2,
    with I, II the single and double integrals from x[0] of the spline-faired data
    (trapezoids on a grid 16 times finer than the stations).
    """
    x = np.asarray(x, dtype=float)
    grid, faired = _fair(x, np.asarray(alpha, dtype=float))
    at_stations = np.searchsorted(grid, x)
    i1, i3 = _cumulative(grid, faired), _cumulative(grid, faired**3)
    integrals = {"C1": -i1, "C2": -i3 / 3, "C3": -_cumulative(grid, i1), "C4": -_cumulative(grid, i3)}
    return {c: v[:, at_stations] for c, v in integrals.items()}


def extrapolate_to_origin(x, values, points=3):
    """The value at x = 0 of the line through the first few measured points.

    `values` ``(S,)`` at stations `x` gives a float; ``(B, S)``, rows at common
    stations, gives ``(B,)`` (one line per row).
    """
    values = np.asarray(values, dtype=float)
    n = min(points, len(x))
    x, first = np.asarray(x, dtype=float)[:n], values[..., :n]
    if n == 1 or x[0] == 0:
        intercept = first[..., 0]
    else:
        intercept = np.polyfit(x, first.T, 1)[1]
    return float(intercept) if intercept.ndim == 0 else np.array(intercept)


def default_start(model, flights, fixed):
    """Observed states from the first stations (extrapolated to x = 0), others 0."""
    start = {}
    for flight in flights:
        for channel, state in (model.channels.items() if hasattr(model.channels, "items") else ()):
            if channel in flight.columns:
                x, values = _measured(flight, channel)
                if len(x):
                    start[f"{state}0[{flight.name}]"] = extrapolate_to_origin(x, values)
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


def pitch_cubic_start(model, flights, fixed):
    """Eq. A2 starting values for `pitch-cubic`, as candidates for the fitter to rank.

    Returns the full solution (C1..C4 from the integrals) and the linear one (C2 = C4
    = 0, as the paper's Appendix recommends when the nonlinearities are modest); the
    fitter starts from whichever simulates closer to the data.
    """
    system = functools.cache(lambda: _a2_system(flights))  # the integrals serve both variants
    makers = [lambda: _eq_a2(model, flights, fixed, system())]
    if not {"C2", "C4"} <= set(fixed):
        makers.append(lambda: _eq_a2(model, flights, {**fixed, "C2": 0.0, "C4": 0.0}, system()))
    estimate = oscillation_estimate(flights, "alpha")
    if estimate is not None:
        makers.append(lambda: _linear_oscillation(estimate["shared"], fixed))
        makers.append(lambda: _quasi_linear(model, estimate["flights"], fixed, flights))
    candidates = []
    for make in makers:  # one heuristic failing must not take the others with it
        try:
            candidates.append(make())
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            continue
    return [c for c in candidates if c and all(np.isfinite(v) for v in c.values())]


def _linear_oscillation(shared, fixed):
    """C1, C3 and initial conditions of the damped sinusoid common to all flights."""
    omega, sigma, amplitudes = shared
    linear = {"C1": 2 * sigma, "C2": 0.0, "C3": omega**2 + sigma**2, "C4": 0.0}
    start = {c: v for c, v in linear.items() if c not in fixed}
    for name, (a, b) in amplitudes.items():
        start[f"alpha0[{name}]"], start[f"dalpha0[{name}]"] = a, -sigma * a + omega * b
    return start


def _quasi_linear(model, per_flight, fixed, flights):
    """Eq. 2 coefficients from the per-flight frequency and damping at different
    amplitudes (the quasi-linear method the paper cites): for alpha ~ A cos(omega x),
    omega^2 = C3 + (3/4) C4 A^2 and the amplitude decays at (C1 + C2 A^2 / 4) / 2.
    Needs flights of different amplitudes for the cubic terms; otherwise linear."""
    rows = []
    for flight in flights:
        if flight.name not in per_flight:
            continue
        omega, sigma, a, b = per_flight[flight.name]
        x, _ = _measured(flight, "alpha")
        amplitude = np.hypot(a, b) * np.exp(-sigma * x.mean())  # mid-flight amplitude
        rows.append((omega**2 + sigma**2, 2 * sigma, amplitude**2, flight.name, omega, sigma, a, b))
    if not rows:
        return {}
    frequency2, damping, amplitude2 = (np.array([r[i] for r in rows]) for i in range(3))
    spread = amplitude2.max() > 1.5 * amplitude2.min() and len(rows) >= 2
    values = {}
    for linear, cubic, weight, target in (("C3", "C4", 0.75, frequency2), ("C1", "C2", 0.25, damping)):
        if linear in fixed:
            values[linear] = fixed[linear]
        if spread and cubic not in fixed and linear not in fixed:
            design = np.stack([np.ones_like(amplitude2), weight * amplitude2], axis=1)
            (values[linear], values[cubic]), *_ = np.linalg.lstsq(design, target, rcond=None)
        else:
            values.setdefault(cubic, fixed.get(cubic, 0.0))
            values.setdefault(linear, float(np.mean(target - weight * values[cubic] * amplitude2)))
    # Initial conditions with these coefficients: Eq. A2 over each flight's first
    # period and a half only, where the integrals of the faired data are still
    # accurate (only alpha(x1) and K remain unknown), carried back to x = 0.
    coefficients = {c: float(values.get(c, fixed.get(c, 0.0))) for c in ("C1", "C2", "C3", "C4")}
    early = []
    for flight, row in zip([f for f in flights if f.name in per_flight], rows):
        x = flight.x
        window = x <= x[0] + 3 * np.pi / row[4]
        early.append(flight.select(window) if window.sum() >= 4 else flight)
    start = _eq_a2(model, early, coefficients)
    if not start:
        return {}
    return {k: v for k, v in start.items() if k not in fixed}


def _a2_system(flights):
    """``[(f, flight, x, alpha, columns)]``: the measured angles and Eq. A2 integral
    columns (`a2_columns`) of every flight `f` with at least 3 measured angles."""
    system = []
    for f, flight in enumerate(flights):
        x, alpha = _measured(flight, "alpha")
        if len(x) >= 3:
            system.append((f, flight, x, alpha, {c: v[0] for c, v in a2_columns(x, alpha[None]).items()}))
    return system


def _eq_a2(model, flights, fixed, system=None):
    """Eq. A2's linear least squares: C1..C4 not in `fixed` shared by `flights`, with
    per-flight alpha(x1) and K, carried back to x = 0 (`system`: `_a2_system` of
    `flights`, if already computed)."""
    coefficients = ("C1", "C2", "C3", "C4")
    free = [c for c in coefficients if c not in fixed]
    rows, rhs, blocks = [], [], []
    for f, flight, x, alpha, columns in _a2_system(flights) if system is None else system:
        known = sum((fixed[c] * columns[c] for c in coefficients if c in fixed), np.zeros(len(x)))
        local = np.zeros((len(x), 2 * len(flights)))
        local[:, 2 * f], local[:, 2 * f + 1] = 1.0, x - x[0]
        rows.append(np.column_stack([local] + [columns[c] for c in free]))
        rhs.append(alpha - known)
        blocks.append((f, flight, x[0]))
    if not rows:
        return {}
    solution, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    values = {c: fixed.get(c, 0.0) for c in coefficients}
    values.update(zip(free, solution[2 * len(flights):]))
    if not values["C3"] > 0:  # not oscillatory: no useful estimate
        return {}
    start = dict(values)
    index = np.array([f for f, _, _ in blocks])
    a1, k = solution[2 * index], solution[2 * index + 1]
    da1 = k - values["C1"] * a1 - values["C2"] * a1**3 / 3
    state = carry_back(model, values, {"alpha": a1, "dalpha": da1}, np.array([x1 for _, _, x1 in blocks]))
    for b, (_, flight, _) in enumerate(blocks):
        start[f"alpha0[{flight.name}]"] = float(state["alpha"][b])
        start[f"dalpha0[{flight.name}]"] = float(state["dalpha"][b])
    return start


def oscillation_estimate(flights, channel, *, frequencies=400, dampings=41):
    """Damped oscillations fitted by search, common to all flights and per flight.

    Each flight's channel is fitted by ``exp(-sigma x) (a cos(omega x) + b sin(omega x))``
    (linear least squares in a, b) on a grid of (omega, sigma), which works for
    sparse, unevenly spaced stations where a spectrum would not. Returns ``{"shared":
    (omega, sigma, {flight: (a, b)}), "flights": {flight: (omega, sigma, a, b)}}`` at
    the grid points of least squared error (refined once), or None when there is
    too little data.

    400 frequencies put ~35 grid points within the frequency change that slips one
    cycle over the span; the refinement resolves a 20th of a grid step. Measured on
    the Gemini flights: the same frequencies as 1,500 to 2e-4 relative, 10x faster.
    """
    data = [(f.name, *_measured(f, channel)) for f in flights]
    data = [d for d in data if len(d[1]) >= 4]
    if not data:
        return None
    span = max(x[-1] for _, x, _ in data)
    spacing = min(np.median(np.diff(x)) for _, x, _ in data)
    omegas = np.linspace(np.pi / span, np.pi / spacing, frequencies)
    sigmas = np.linspace(-2.0, 2.0, dampings) / span
    errors = [_sinusoid_error(x, y, omegas, sigmas)[0] for _, x, y in data]
    shared = _refine(data, omegas, sigmas, sum(errors))
    amplitudes = {name: _amplitude(x, y, *shared) for name, x, y in data}
    per_flight = {}
    for (name, x, y), error in zip(data, errors):
        omega, sigma = _refine([(name, x, y)], omegas, sigmas, error)
        per_flight[name] = (omega, sigma, *_amplitude(x, y, omega, sigma))
    return {"shared": (*shared, amplitudes), "flights": per_flight}


def _refine(data, omegas, sigmas, error):
    i, j = np.unravel_index(np.argmin(error), error.shape)
    omega, sigma = omegas[i], sigmas[j]
    d_omega, d_sigma = omegas[1] - omegas[0], sigmas[1] - sigmas[0]
    fine_omegas = np.linspace(omega - d_omega, omega + d_omega, 41)
    fine_sigmas = np.linspace(sigma - d_sigma, sigma + d_sigma, 41)
    fine = sum(_sinusoid_error(x, y, fine_omegas, fine_sigmas)[0] for _, x, y in data)
    i, j = np.unravel_index(np.argmin(fine), fine.shape)
    return float(fine_omegas[i]), float(fine_sigmas[j])


def _amplitude(x, y, omega, sigma):
    _, a, b = _sinusoid_error(x, y, np.array([omega]), np.array([sigma]))
    return float(a[0, 0]), float(b[0, 0])


def _sinusoid_error(x, y, omegas, sigmas):
    """Squared error and amplitudes of the best (a, b) at every (omega, sigma).

    The normal equations' sums over stations separate into the oscillation (W, n)
    and the envelope (D, n) factors, so each is one matrix product, not a (W, D, n)
    array: e.g. sum_n (e cos)^2 = cos^2 @ (e^2)^T.
    """
    envelope = np.exp(-np.outer(sigmas, x))  # (D, n)
    phase = np.outer(omegas, x)  # (W, n)
    cos, sin = np.cos(phase), np.sin(phase)
    squared = (envelope**2).T  # (n, D)
    cc, ss, cs = (cos * cos) @ squared, (sin * sin) @ squared, (cos * sin) @ squared
    cy, sy = (cos * y) @ envelope.T, (sin * y) @ envelope.T
    det = cc * ss - cs**2
    det = np.where(np.abs(det) > 1e-300, det, np.inf)
    a, b = (ss * cy - cs * sy) / det, (cc * sy - cs * cy) / det
    error = (y**2).sum() - a * cy - b * sy
    return error, a, b


def matrix_pencil(x, signal, order):
    """Exponents ``s_k`` of ``signal(x) ~ sum c_k exp(s_k x)`` on a uniform grid `x`."""
    n = len(signal)
    pencil = max(order, n // 3)
    hankel = np.array([signal[i: i + pencil + 1] for i in range(n - pencil)])
    _, _, vh = np.linalg.svd(hankel, full_matrices=False)
    v = vh[:order].T  # rows of vh span the windows (1, z, z^2, ...) of the modes
    z = np.linalg.eigvals(np.linalg.pinv(v[:-1]) @ v[1:])
    return np.log(z.astype(complex)) / (x[1] - x[0])


def _amplitudes(x, signal, exponents):
    basis = np.exp(np.outer(x, exponents))
    amplitudes, *_ = np.linalg.lstsq(basis, signal, rcond=None)
    return amplitudes


def tricyclic_start(model, flights, fixed, density=None):
    """Closed-form starting values for `tricyclic` from a matrix pencil of beta + i alpha.

    Coefficients come from the flight with the most stations and are shared; the
    initial conditions of every flight come from its own modal fit.
    """
    estimates = [_tricyclic_flight(flight) for flight in flights]
    estimates = [e for e in estimates if e is not None]
    if not estimates:
        return {}
    best = max(estimates, key=lambda e: e["stations"])
    start = {k: best[k] for k in ("p", "A1", "A2", "A3", "A4")}
    for e in estimates:
        start.update({f"{s}0[{e['flight']}]": e[s] for s in ("alpha", "dalpha", "beta", "dbeta")})
    return start


def _tricyclic_flight(flight):
    if not {"alpha", "beta", "Ix_Iy"} <= set(flight.columns):
        return None
    given = np.isfinite(flight.columns["alpha"]) & np.isfinite(flight.columns["beta"])
    x = flight.x[given]
    if len(x) < 8:
        return None
    xi = flight.columns["beta"][given] + 1j * flight.columns["alpha"][given]
    uniform = np.linspace(x[0], x[-1], 2 * len(x))
    resampled = np.interp(uniform, x, xi.real) + 1j * np.interp(uniform, x, xi.imag)
    exponents = matrix_pencil(uniform - x[0], resampled, 3)
    ix_iy = flight.constant("Ix_Iy")
    # Which exponent is the trim mode (undamped, at -p, consistent with P = Ix_Iy p)?
    def mismatch(k):
        pair = [exponents[j] for j in range(3) if j != k]
        return abs(exponents[k].real) + abs(-sum(pair).imag - ix_iy * -exponents[k].imag)
    trim = min(range(3), key=mismatch)
    pair = np.array([exponents[j] for j in range(3) if j != trim])
    p = -exponents[trim].imag
    a1 = -float(pair.sum().real)
    a2 = float((pair[0] * pair[1]).real)
    exponents = np.array([pair[0], pair[1], -1j * p])
    amplitudes = _amplitudes(x, xi, exponents)
    k = amplitudes[2]
    trim_moment = -k * (a2 - p**2 + p * ix_iy * p - 1j * p * a1)
    xi0 = amplitudes.sum()
    dxi0 = (amplitudes * exponents).sum()
    if not all(np.isfinite([p, a1, a2, xi0, dxi0])):
        return None
    return {
        "flight": flight.name, "stations": len(x), "p": float(p), "A1": a1, "A2": a2,
        "A3": float(trim_moment.real), "A4": float(trim_moment.imag),
        "alpha": float(xi0.imag), "dalpha": float(dxi0.imag), "beta": float(xi0.real), "dbeta": float(dxi0.real),
    }


