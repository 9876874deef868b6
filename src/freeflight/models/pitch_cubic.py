"""``pitch-cubic``: planar pitching with cubic static and damping moments (Eq. 2).

Chapman & Kirk (1970), Eq. 2, with primes denoting d/dx along the flight path::

    alpha'' + (C1 + C2 alpha^2) alpha' + (C3 + C4 alpha^2) alpha = 0

``alpha`` in degrees, ``x`` in ft (or m), so C1 is 1/ft, C2 1/(ft deg^2), C3 1/ft^2 and
C4 1/(ft^2 deg^2). C1, C2 define the damping moment (positive C1 damps), C3, C4 the
static moment (positive C3 restores). The initial conditions ``alpha0`` (deg) and
``dalpha0`` (deg/ft) are alpha(0) and alpha'(0) at x = 0 of each flight.

Starting values (the paper's Appendix): the integral-equation linear least squares of
Eq. A2. Twice integrating Eq. 2 from the first station x1 gives, at every station,

    alpha(x) = alpha(x1) + K (x - x1) - C1 I[alpha] - C2/3 I[alpha^3]
               - C3 II[alpha] - C4 II[alpha^3],      K = alpha'(x1) + C1 alpha(x1) + C2 alpha(x1)^3 / 3

with I, II the single and double integrals from x1 of the spline-faired data; the
equations of all flights are solved together (shared C1..C4, per-flight alpha(x1), K)
and the state at x1 is carried back to x = 0. Beside the full solution: the linear one
(C2 = C4 = 0), the damped sinusoid common to all flights, and the quasi-linear
estimate from per-flight frequencies at different amplitudes; the fitter starts from
the candidate that simulates closest to the data. `batch_start` computes the two Eq.
A2 candidates of many single-flight fits at once.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from .._blocks import MIN_FLIGHTS, lstsq as block_lstsq
from .._model import Example, Model
from .._start import (carry_back, check_finite, common_stations, cumulative, damped_sinusoids, fair,
                      oscillation_estimate)


def pitch_cubic(x, state, coef, inputs):
    """Eq. 2: the state (alpha, alpha') and its derivative with respect to x."""
    alpha, dalpha = state["alpha"], state["dalpha"]
    damping = coef["C1"] + coef["C2"] * alpha**2
    restoring = coef["C3"] + coef["C4"] * alpha**2
    return {"alpha": dalpha, "dalpha": -damping * dalpha - restoring * alpha}


def pitch_cubic_density(x, state, coef, inputs):
    """Eq. 2 with both moments scaled by the density ratio 1 + g x (as Eq. 10 does Eq. 9):
    alpha'' + (1 + g x) [(C1 + C2 alpha^2) alpha' + (C3 + C4 alpha^2) alpha] = 0."""
    alpha, dalpha = state["alpha"], state["dalpha"]
    scale = 1.0 + coef["rho_gradient"] * x
    damping = coef["C1"] + coef["C2"] * alpha**2
    restoring = coef["C3"] + coef["C4"] * alpha**2
    return {"alpha": dalpha, "dalpha": -scale * (damping * dalpha + restoring * alpha)}


# -- starting values -----------------------------------------------------------------------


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
    grid, faired = fair(x, np.asarray(alpha, dtype=float))
    at_stations = np.searchsorted(grid, x)
    i1, i3 = cumulative(grid, faired), cumulative(grid, faired**3)
    integrals = {"C1": -i1, "C2": -i3 / 3, "C3": -cumulative(grid, i1), "C4": -cumulative(grid, i3)}
    return {c: v[:, at_stations] for c, v in integrals.items()}


def pitch_cubic_start(model, flights, fixed):
    """Eq. A2 starting values for `pitch-cubic`, as candidates for the fitter to rank.

    Returns the full solution (C1..C4 from the integrals) and the linear one (C2 = C4
    = 0, as the paper's Appendix recommends when the nonlinearities are modest); the
    fitter starts from whichever simulates closer to the data. Every candidate is
    computed on rows of flights that share their stations (`_a2_system`), so that a
    joint fit of many flights has no per-flight host loop.
    """
    system = functools.cache(lambda: _a2_system(flights))  # the integrals serve every candidate
    makers = [lambda: _eq_a2(model, flights, fixed, system())]
    if not {"C2", "C4"} <= set(fixed):
        makers.append(lambda: _eq_a2(model, flights, {**fixed, "C2": 0.0, "C4": 0.0}, system()))
    estimate = oscillation_estimate(flights, "alpha")
    if estimate is not None:
        makers.append(lambda: _linear_oscillation(estimate["shared"], fixed))
        makers.append(lambda: _quasi_linear(model, estimate["flights"], fixed, flights, system()))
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


def _quasi_linear(model, per_flight, fixed, flights, system=None):
    """Eq. 2 coefficients from the per-flight frequency and damping at different
    amplitudes (the quasi-linear method the paper cites): for alpha ~ A cos(omega x),
    omega^2 = C3 + (3/4) C4 A^2 and the amplitude decays at (C1 + C2 A^2 / 4) / 2.
    Needs flights of different amplitudes for the cubic terms; otherwise linear."""
    system = _a2_system(flights) if system is None else system
    rows = np.array([k for k, name in enumerate(system.names) if name in per_flight], dtype=int)
    if not len(rows):
        return {}
    system = system.take(rows)
    omega, sigma, a, b = np.array([per_flight[name] for name in system.names]).T
    middle = np.sum(system.x * system.mask, axis=1) / np.sum(system.mask, axis=1)
    amplitude2 = (np.hypot(a, b) * np.exp(-sigma * middle)) ** 2  # mid-flight amplitude
    frequency2, damping = omega**2 + sigma**2, 2 * sigma
    spread = amplitude2.max() > 1.5 * amplitude2.min() and len(rows) >= 2
    values = {}
    for linear, cubic, weight, target in (("C3", "C4", 0.75, frequency2), ("C1", "C2", 0.25, damping)):
        if linear in fixed:
            values[linear] = fixed[linear]
        if spread and cubic not in fixed and linear not in fixed:
            design = np.stack([np.ones_like(amplitude2), weight * amplitude2], axis=1)
            check_finite(design, target)  # LAPACK on non-finite input writes to stderr
            (values[linear], values[cubic]), *_ = np.linalg.lstsq(design, target, rcond=None)
        else:
            values.setdefault(cubic, fixed.get(cubic, 0.0))
            values.setdefault(linear, float(np.mean(target - weight * values[cubic] * amplitude2)))
    # Initial conditions with these coefficients: Eq. A2 over each flight's first
    # period and a half only, where the integrals of the faired data are still
    # accurate (only alpha(x1) and K remain unknown), carried back to x = 0.
    coefficients = {c: float(values.get(c, fixed.get(c, 0.0))) for c in ("C1", "C2", "C3", "C4")}
    early = system.mask & (system.x <= system.x[:, :1] + 3 * np.pi / omega[:, None])
    early = np.where(early.sum(axis=1, keepdims=True) >= 4, early, system.mask)
    start = _eq_a2(model, flights, coefficients, system, window=early)
    if not start:
        return {}
    return {k: v for k, v in start.items() if k not in fixed}


@dataclasses.dataclass(frozen=True)
class _A2System:
    """The measured angles and Eq. A2 integral columns (`a2_columns`) of the flights
    with at least 3 measured angles, as rows: `names` ``(F,)``; `x`, `alpha`, `mask`
    ``(F, n)`` (each flight's measured stations first, zeros after); `columns`
    ``{C1..C4: (F, n)}``."""

    names: tuple
    x: np.ndarray
    alpha: np.ndarray
    mask: np.ndarray
    columns: dict

    def take(self, rows) -> "_A2System":
        return _A2System(tuple(self.names[r] for r in rows), self.x[rows], self.alpha[rows], self.mask[rows],
                         {c: v[rows] for c, v in self.columns.items()})


def _a2_system(flights) -> _A2System:
    """`_A2System` of `flights`, the integrals computed once per set of common stations."""
    groups = common_stations(flights, "alpha", minimum=3)
    if not groups:
        return _A2System((), np.zeros((0, 0)), np.zeros((0, 0)), np.zeros((0, 0), bool), {})
    n = max(len(x) for x, _, _ in groups)
    indices = np.concatenate([i for _, _, i in groups])
    order = np.argsort(indices)

    def stack(per_group):  # every group's rows padded to n stations, in the flights' order
        return np.concatenate([np.pad(rows, ((0, 0), (0, n - rows.shape[1]))) for rows in per_group])[order]

    integrals = [a2_columns(x, rows) for x, rows, _ in groups]
    return _A2System(names=tuple(flights[i].name for i in indices[order]),
                     x=stack([np.broadcast_to(x, rows.shape) for x, rows, _ in groups]),
                     alpha=stack([rows for _, rows, _ in groups]),
                     mask=stack([np.ones(rows.shape, bool) for _, rows, _ in groups]),
                     columns={c: stack([i[c] for i in integrals]) for c in ("C1", "C2", "C3", "C4")})


def _eq_a2(model, flights, fixed, system=None, window=None):
    """Eq. A2's linear least squares: C1..C4 not in `fixed` shared by `flights`, with
    per-flight alpha(x1) and K, carried back to x = 0 (`system`: `_a2_system` of
    `flights`, if already computed; `window` ``(F, n)``: the rows of `system` to use,
    default all measured ones)."""
    coefficients = ("C1", "C2", "C3", "C4")
    free = [c for c in coefficients if c not in fixed]
    system = _a2_system(flights) if system is None else system
    if not system.names:
        return {}
    use = system.mask if window is None else window
    x1 = system.x[:, 0]
    known = sum((fixed[c] * system.columns[c] for c in coefficients if c in fixed), np.zeros(system.x.shape))
    own = np.stack([use * 1.0, use * (system.x - x1[:, None])], axis=2)
    shared = np.stack([use * system.columns[c] for c in free], axis=2) if free else np.zeros(own.shape[:2] + (0,))
    rhs = use * (system.alpha - known)
    check_finite(shared, own, rhs)  # LAPACK on non-finite input writes to stderr
    f, n = rhs.shape
    if f >= MIN_FLIGHTS:  # block-arrow: each flight's alpha(x1) and K eliminated (freeflight._blocks)
        coefficient_values, local = block_lstsq(shared, own, rhs)
    else:
        design = np.zeros((f, n, 2 * f + len(free)))
        for b in range(f):
            design[b, :, 2 * b: 2 * b + 2] = own[b]
        design[:, :, 2 * f:] = shared
        solution, *_ = np.linalg.lstsq(design.reshape(f * n, -1), rhs.ravel(), rcond=None)
        local, coefficient_values = solution[: 2 * f].reshape(-1, 2), solution[2 * f:]
    values = {c: fixed.get(c, 0.0) for c in coefficients}
    values.update(zip(free, coefficient_values))
    if not values["C3"] > 0:  # not oscillatory: no useful estimate
        return {}
    start = dict(values)
    a1, k = local[:, 0], local[:, 1]
    da1 = k - values["C1"] * a1 - values["C2"] * a1**3 / 3
    state = carry_back(model, values, {"alpha": a1, "dalpha": da1}, x1)
    for name, alpha0, dalpha0 in zip(system.names, state["alpha"], state["dalpha"]):
        start[f"alpha0[{name}]"], start[f"dalpha0[{name}]"] = float(alpha0), float(dalpha0)
    return start


def pitch_cubic_batch_start(model, x, channels, fixed) -> list[dict]:
    """Start candidates of B flights each fitted alone, at common stations `x` with
    every alpha measured (``channels["alpha"]``: ``(B, S)``; ``fixed``: ``{base:
    (B,)}``), vectorised: ``[{base: (B,) values}]``, NaN where a candidate is unusable
    for a flight (C3 <= 0): Eq. A2's linear solution (C2 = C4 = 0) and each flight's
    damped sinusoid (`pitch_cubic_start`'s second and third candidates, to rounding).

    Not the full Eq. A2 solution: on single noisy flights the integrals of alpha^3
    make its C4 wild (a restoring moment vanishing within 1.5 times the flight's own
    angles in 37% of 4-18 deg flights with 0.3 deg noise), and such a motion, whose
    integration its batch shares, takes tiny steps until it blows up. Measured on
    4,000 flights of each B3 campaign: the same convergence (4,000 and 3,995 of 4,000)
    and accuracy, 12-14% more fits per second without it. A flight that does not
    converge is refitted from the single fit's candidates, which include it.
    """
    alpha = np.asarray(channels["alpha"], dtype=float)
    if len(x) < 3:
        return []
    candidates = []
    if not {"C2", "C4"} <= set(fixed):
        linear = {**fixed, "C2": np.zeros(len(alpha)), "C4": np.zeros(len(alpha))}
        candidates.append(_eq_a2_batch(model, x, alpha, a2_columns(x, alpha), linear))
        # Each flight's damped sinusoid: where noise spoils the integrals of Eq. A2
        # (0.3 deg on 3-deg motion), the frequency still starts the corrections well.
        omega, sigma, a, b = damped_sinusoids(x, alpha)
        oscillation = {"C1": 2 * sigma, "C2": np.zeros(len(alpha)), "C3": omega**2 + sigma**2,
                       "C4": np.zeros(len(alpha)), "alpha0": a, "dalpha0": -sigma * a + omega * b}
        candidates.append({k: v for k, v in oscillation.items() if k not in fixed})
    else:  # the nonlinear terms are fixed: Eq. A2 with them is the linear solution
        candidates.append(_eq_a2_batch(model, x, alpha, a2_columns(x, alpha), fixed))
    return candidates


def _eq_a2_batch(model, x, alpha, columns, fixed):
    """`_eq_a2` of every flight alone: its own C1..C4 (those not in `fixed`,
    ``{base: (B,)}``), alpha(x1) and K by QR, its state carried back to x = 0."""
    b = len(alpha)
    coefficients = ("C1", "C2", "C3", "C4")
    free = [c for c in coefficients if c not in fixed]
    known = sum((fixed[c][:, None] * columns[c] for c in coefficients if c in fixed), np.zeros_like(alpha))
    design = np.concatenate([np.ones((b, len(x), 1)), np.broadcast_to((x - x[0])[None, :, None], (b, len(x), 1)),
                             np.stack([columns[c] for c in free], axis=2)], axis=2)
    # A flight whose integrals or data are not finite (absurd data) gets a harmless
    # stand-in system and no estimate: LAPACK on non-finite input writes to stderr.
    finite = np.all(np.isfinite(design), axis=(1, 2)) & np.all(np.isfinite(alpha - known), axis=1)
    design = np.where(finite[:, None, None], design, np.eye(len(x), design.shape[2]))
    target = np.where(finite[:, None], alpha - known, 0.0)
    norms = np.linalg.norm(design, axis=1, keepdims=True)
    norms = np.where(norms > 0, norms, 1.0)
    q, rr = np.linalg.qr(design / norms)
    with np.errstate(all="ignore"):
        rhs = np.einsum("bsk,bs->bk", q, target)
        try:
            solution = np.linalg.solve(rr, rhs[..., None])[..., 0] / norms[:, 0, :]
        except np.linalg.LinAlgError:
            solution = np.stack([np.linalg.lstsq(r_, h_, rcond=None)[0] for r_, h_ in zip(rr, rhs)]) / norms[:, 0, :]
    values = {c: fixed.get(c, None) for c in coefficients}
    for k, c in enumerate(free):
        values[c] = solution[:, 2 + k]
    a1, k = solution[:, 0], solution[:, 1]
    usable = finite & np.isfinite(solution).all(axis=1) & (values["C3"] > 0)
    da1 = k - values["C1"] * a1 - values["C2"] * a1**3 / 3
    state = carry_back(model, {c: values[c] for c in coefficients}, {"alpha": a1, "dalpha": da1}, float(x[0]))
    out = {c: np.where(usable, values[c], np.nan) for c in coefficients if c not in fixed}
    out["alpha0"] = np.where(usable, state["alpha"], np.nan)
    out["dalpha0"] = np.where(usable, state["dalpha"], np.nan)
    return out


MODEL = Model(
    name="pitch-cubic",
    states=("alpha", "dalpha"),
    coefficients=("C1", "C2", "C3", "C4"),
    vector_field=pitch_cubic,
    channels={"alpha": "alpha"},
    roles={"C1": "damping", "C2": "damping-cubic", "C3": "static", "C4": "static-cubic"},
    start=pitch_cubic_start,
    batch_start=pitch_cubic_batch_start,
    density_variant=pitch_cubic_density,
    units={
        "C1": "1/L",
        "C2": "1/(L deg^2)",
        "C3": "1/L^2",
        "C4": "1/(L^2 deg^2)",
        "alpha0": "deg",
        "dalpha0": "deg/L",
    },
    description=(
        "Planar pitching motion with cubic static and damping moments, Chapman & Kirk "
        "Eq. 2: alpha'' + (C1 + C2 alpha^2) alpha' + (C3 + C4 alpha^2) alpha = 0."
    ),
    # The paper's Gemini coefficients (case 2), run575's launch, range noise.
    example=Example({"C1": -0.00607, "C2": 0.000105, "C3": 0.0208, "C4": -0.0000375, "alpha0": 15.0,
                     "dalpha0": 0.3}, stations=24, length=200.0, first=5.0, noise=0.3),
)
