"""Regenerate `stats_table.py`: the hand-written tails freeflight used before SciPy.

The table pins what `freeflight._diagnose.stats` returned when it was written with
`math` only (Numerical Recipes' incomplete gamma and beta functions), over a grid of
arguments that includes the extremes, next to a 70-digit reference from mpmath.
`test_stats_table.py` holds the SciPy-based module to both.

Run from the repository root, with mpmath installed (it is not a test dependency:
the table is committed):

    git show f443d4d:src/freeflight/_diagnose/stats.py > /tmp/old_stats.py
    python tests/make_stats_table.py /tmp/old_stats.py > tests/stats_table.py

The reference uses other formulas than the old code: ``I_x(a, b)`` as
``x^a (1-x)^b / (a B(a, b)) 2F1(a+b, 1; a+1; x)`` (a series of positive terms) on
the side ``x < (a+1)/(a+b+2)`` and ``1 - I_{1-x}(b, a)`` on the other, ``Q(a, x)``
from `mpmath.gammainc`, the normal tail from `mpmath.erfc`.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import sys

F_STAT = [0.0, 1e-12, 1e-6, 0.01, 0.5, 1.0, 2.0, 3.5, 10.0, 40.0, 500.0, 1e4, 1e8, math.inf]
F_DFN = [1, 2, 3, 12, 100]
F_DFD = [1, 2, 5, 37, 400, 100000]
T_STAT = [-math.inf, -50.0, -8.0, -1.5, -1e-8, 0.0, 0.5, 2.0, 8.0, 30.0, 1000.0, math.inf]
T_DOF = [1, 2, 4, 10, 50, 500, 100000]
CHI_Q = [0.0, 1e-10, 0.5, 5.0, 30.0, 300.0, 3000.0, math.inf]
CHI_DOF = [1, 2, 3, 10, 100, 1000]
NORM_Z = [-40.0, -8.0, -1.0, 0.0, 1e-9, 1.0, 5.0, 8.0, 20.0, 37.0, 38.5]


def cases():
    """Every (function name, arguments) of the grid, in the table's order."""
    for s, n, d in itertools.product(F_STAT, F_DFN, F_DFD):
        yield "f_sf", (s, n, d)
    for t, v in itertools.product(T_STAT, T_DOF):
        yield "t_sf", (t, v)
        yield "t_two_sided", (t, v)
    for q, v in itertools.product(CHI_Q, CHI_DOF):
        yield "chi2_sf", (q, v)
    for z in NORM_Z:
        yield "normal_sf", (z,)


def reference(name, args, digits=70):
    """The value of `name` at `args` to about `digits` significant digits (mpmath)."""
    import mpmath as mp

    mp.mp.dps = digits
    big = mp.mpf

    def series(x, a, b):
        front = mp.exp(a * mp.log(x) + b * mp.log1p(-x) - mp.log(a) - mp.log(mp.beta(a, b)))
        total = term = big(1)
        k, eps = 0, big(2) ** (-mp.mp.prec - 10)
        while True:
            term *= (a + b + k) / (a + 1 + k) * x
            total += term
            k += 1
            if term < eps * total and (a + b + k) * x < a + 1 + k:  # past the peak, converged
                return front * total

    def beta(x, a, b):
        x, a, b = big(x), big(a), big(b)
        if x <= 0 or x >= 1:
            return big(0) if x <= 0 else big(1)
        return series(x, a, b) if x < (a + 1) / (a + b + 2) else 1 - series(1 - x, b, a)

    def upper_gamma(a, x):
        a, x = big(a), big(x)
        if x <= 0 or mp.isinf(x):
            return big(1) if x <= 0 else big(0)
        return mp.gammainc(a, x, mp.inf, regularized=True)

    def two_sided(t, v):
        t, v = big(t), big(v)
        return big(0) if mp.isinf(t) else beta(v / (v + t * t), v / 2, big(1) / 2)

    if name == "f_sf":
        s, n, d = map(big, args)
        if s <= 0 or mp.isinf(s):
            return big(1) if s <= 0 else big(0)
        return beta(d / (d + n * s), d / 2, n / 2)
    if name == "t_two_sided":
        return two_sided(*args)
    if name == "t_sf":
        half = two_sided(*args) / 2
        return half if args[0] >= 0 else 1 - half
    if name == "chi2_sf":
        return upper_gamma(big(args[1]) / 2, big(args[0]) / 2)
    if name == "normal_sf":
        return mp.erfc(big(args[0]) / mp.sqrt(2)) / 2
    raise ValueError(name)


def main(old_module_path):
    spec = importlib.util.spec_from_file_location("old_stats", old_module_path)
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)
    print('"""The old hand-written distribution tails and a 70-digit reference (see make_stats_table.py).')
    print()
    print("Rows: (function name, arguments, value of the old `math`-only code at commit f443d4d,")
    print("mpmath reference rounded to float64). Generated; do not edit.")
    print('"""')
    print()
    print("inf = float(\"inf\")")
    print()
    print("ROWS = [")
    for name, args in cases():
        value = getattr(old, name)(*args)
        print(f"    ({name!r}, {tuple(args)!r}, {value!r}, {float(reference(name, args))!r}),")
    print("]")


if __name__ == "__main__":
    main(sys.argv[1])
