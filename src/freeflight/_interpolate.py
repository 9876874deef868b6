"""Interpolation of known profiles (density, time, control inputs, ...) along x.

Each profile is interpolated by one of `KINDS`, chosen per input
(``interpolation={"de": "linear"}``; default ``"cubic"``):

- ``"cubic"``: a C2 cubic spline, smooth in x, which adaptive step control needs,
  for smooth profiles such as density. End conditions are clamped, with end slopes
  from the quadratic through the three end points (fourth-order accurate inside,
  third at the ends); two points give a straight line.
- ``"linear"``: straight lines between the samples (a sampled step-like input such as
  an elevator deflection: a cubic overshoots its steps);
- ``"previous"``: each sample held until the next (zero-order hold).

All three are stored alike, as per-segment cubics ``a + b dx + c dx^2 + d dx^3`` fitted
once in NumPy when a problem is built and evaluated in JAX inside the vector field.

Kept rather than diffrax's `CubicInterpolation`: its `backward_hermite_coefficients`
give a C1 Hermite cubic with backward-difference slopes (first-order accurate, a jump
in the second derivative at every knot, which the step controller sees), where this
spline is C2 with fourth-order slopes; interpax would add a dependency for these
few dozen lines (issue #20).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


#: The interpolations of a known profile.
KINDS = ("cubic", "linear", "previous")


def resolve(model, interpolation) -> dict[str, str]:
    """``{profile: kind}`` for every known profile of `model` (default ``"cubic"``);
    `ParameterError` for a name that is not a profile of the model or a kind not in
    `KINDS`."""
    from ._errors import ParameterError
    from ._parameters import mapping_argument

    chosen = dict(mapping_argument(interpolation, "interpolation"))
    for name, kind in chosen.items():
        if name not in model.profiles:
            raise ParameterError(f"interpolation: {name!r} is not a known profile of model {model.name!r} "
                                 f"(profiles: {', '.join(model.profiles) or 'none'})")
        if kind not in KINDS:
            raise ParameterError(f"interpolation[{name!r}]: unknown interpolation {kind!r}; use one of "
                                 f"{', '.join(KINDS)}")
    return {name: chosen.get(name, "cubic") for name in model.profiles}


def spline_coefficients(knots: np.ndarray, values: np.ndarray, kind: str = "cubic") -> np.ndarray:
    """Per-segment cubic coefficients ``(m - 1, 4)``: a + b dx + c dx^2 + d dx^3, of
    the interpolation `kind` (`KINDS`)."""
    knots = np.asarray(knots, dtype=float)
    values = np.asarray(values, dtype=float)
    h = np.diff(knots)
    zeros = np.zeros(len(h))
    if kind == "previous":
        return np.stack([values[:-1], zeros, zeros, zeros], axis=1)
    if kind == "linear":
        return np.stack([values[:-1], np.diff(values) / h, zeros, zeros], axis=1)
    if len(knots) == 2:
        slope = (values[1] - values[0]) / h[0]
        return np.array([[values[0], slope, 0.0, 0.0]])
    slopes = _clamped_slopes(knots, values, h)
    delta = np.diff(values) / h
    c = (3 * delta - 2 * slopes[:-1] - slopes[1:]) / h
    d = (slopes[:-1] + slopes[1:] - 2 * delta) / h**2
    return np.stack([values[:-1], slopes[:-1], c, d], axis=1)


def _end_slope(x0, x1, x2, y0, y1, y2):
    # Derivative at x0 of the quadratic through the three points.
    d1, d2 = x1 - x0, x2 - x0
    return (y1 - y0) * d2 / (d1 * (d2 - d1)) - (y2 - y0) * d1 / (d2 * (d2 - d1))


def _clamped_slopes(x, y, h):
    """Knot slopes of the C2 cubic spline with the given end slopes (tridiagonal)."""
    m = len(x)
    first = _end_slope(x[0], x[1], x[2], y[0], y[1], y[2])
    last = _end_slope(x[-1], x[-2], x[-3], y[-1], y[-2], y[-3])
    delta = np.diff(y) / h
    # Interior equations: h[i] s[i-1] + 2 (h[i-1] + h[i]) s[i] + h[i-1] s[i+1] = rhs.
    lower, diag, upper = np.zeros(m), np.ones(m), np.zeros(m)
    rhs = np.empty(m)
    rhs[0], rhs[-1] = first, last
    lower[1:-1] = h[1:]
    diag[1:-1] = 2 * (h[:-1] + h[1:])
    upper[1:-1] = h[:-1]
    rhs[1:-1] = 3 * (h[1:] * delta[:-1] + h[:-1] * delta[1:])
    return _solve_tridiagonal(lower, diag, upper, rhs)


def _solve_tridiagonal(lower, diag, upper, rhs):
    n = len(diag)
    c, d = np.zeros(n), np.zeros(n)
    c[0], d[0] = upper[0] / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        denominator = diag[i] - lower[i] * c[i - 1]
        c[i] = upper[i] / denominator
        d[i] = (rhs[i] - lower[i] * d[i - 1]) / denominator
    solution = np.empty(n)
    solution[-1] = d[-1]
    for i in range(n - 2, -1, -1):
        solution[i] = d[i] - c[i] * solution[i + 1]
    return solution


def padded_spline(knots: np.ndarray, values: np.ndarray, size: int,
                  kind: str = "cubic") -> tuple[np.ndarray, np.ndarray]:
    """Knots ``(size,)`` and coefficients ``(size - 1, 4)`` padded past the last knot.

    Padding continues as a constant beyond the data, so flights with different
    profile lengths stack into one array; stations never reach the padding because
    profiles are required to cover them.
    """
    knots = np.asarray(knots, dtype=float)
    coefficients = spline_coefficients(knots, values, kind)
    extra = size - len(knots)
    if extra:
        step = max(1.0, abs(knots[-1] - knots[0]))
        knots = np.concatenate([knots, knots[-1] + step * np.arange(1, extra + 1)])
        end = np.array([[float(np.asarray(values)[-1]), 0.0, 0.0, 0.0]])
        coefficients = np.concatenate([coefficients, np.repeat(end, extra, axis=0)])
    return knots, coefficients


def evaluate_spline(knots, coefficients, x):
    """The spline's value at scalar `x` (JAX; differentiable in x)."""
    index = jnp.clip(jnp.searchsorted(knots, x, side="right") - 1, 0, coefficients.shape[0] - 1)
    dx = x - knots[index]
    a, b, c, d = coefficients[index]
    return a + dx * (b + dx * (c + dx * d))
