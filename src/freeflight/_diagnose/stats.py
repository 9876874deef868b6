"""Distribution tails for the diagnosis tests, from `scipy.special`.

The F-test, the t-tests and the Ljung-Box statistic need survival functions
``P(X > statistic)``; they come from the regularized incomplete beta function
``I_x(a, b)`` (`scipy.special.betainc`, its complement `betaincc`) and the upper
regularized incomplete gamma function ``Q(a, x)`` (`gammaincc`, `chdtrc`).

SciPy's own `fdtrc` and `stdtr` lose digits for tiny statistics: ``P(F > 1e-12)``
with (1, 1) degrees of freedom is 3e-11 relative off, ``P(T > -1e-8)`` with one degree
of freedom 3e-9 (0.5000000047 for 0.5000000032). `_beta_tail` therefore passes
whichever of ``x = dfd / (dfd + dfn F)`` and ``1 - x`` is below 1/2 (each formed
without cancellation) and computes the smaller of the tail and its complement
directly; on the grid of `tests/stats_table.py` the results are within 1e-13 relative
of a 70-digit reference (the hand-written code this module replaced: 8e-7).

SciPy is imported on first use, so that ``import freeflight`` does not load it.
All functions take and return Python floats; the degrees of freedom may be non-integer.
"""

from __future__ import annotations

import math


def _special():
    from scipy import special  # deferred: scipy.special adds ~0.2 s to import freeflight

    return special


def _beta_tail(z: float, w: float, a: float, b: float) -> float:
    """``1 - I_z(a, b) = I_w(b, a)``, given both ``z`` and ``w = 1 - z`` (each accurate).

    The argument below 1/2 is the one passed on, and the smaller of ``I`` and ``1 - I``
    is the one SciPy computes: `betaincc` loses digits near ``z = 0`` (2e-12 relative at
    ``z = 1e-16``), where ``1 - betainc`` is exact to rounding.
    """
    special = _special()
    if z > w:
        return float(special.betainc(b, a, w))
    lower = float(special.betainc(a, b, z))
    return 1.0 - lower if lower < 0.5 else float(special.betaincc(a, b, z))


def normal_sf(z: float) -> float:
    """``P(Z > z)`` for a standard normal Z."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))  # erfc keeps the relative accuracy of the far tail


def chi2_sf(statistic: float, dof: float) -> float:
    """``P(X > statistic)`` for X chi-square with `dof` degrees of freedom."""
    if statistic <= 0:
        return 1.0
    return float(_special().chdtrc(dof, statistic))


def f_sf(statistic: float, dfn: float, dfd: float) -> float:
    """``P(F > statistic)`` for F with (`dfn`, `dfd`) degrees of freedom."""
    if statistic <= 0:
        return 1.0
    scaled = dfn * statistic
    if math.isinf(scaled):
        return 0.0
    return _beta_tail(scaled / (dfd + scaled), dfd / (dfd + scaled), 0.5 * dfn, 0.5 * dfd)


def t_sf(statistic: float, dof: float) -> float:
    """``P(T > statistic)`` for Student's T with `dof` degrees of freedom (one-sided)."""
    two_sided = t_two_sided(statistic, dof)
    return 0.5 * two_sided if statistic >= 0 else 1.0 - 0.5 * two_sided


def t_two_sided(statistic: float, dof: float) -> float:
    """``P(|T| > |statistic|)`` for Student's T with `dof` degrees of freedom."""
    square = statistic * statistic
    if math.isinf(square):
        return 0.0
    return _beta_tail(square / (dof + square), dof / (dof + square), 0.5, 0.5 * dof)
