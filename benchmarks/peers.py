"""The tools a user would otherwise pick, fitting Eq. 2 to the same flights.

- `scipy_fit`: ``scipy.optimize.least_squares(method="lm")`` (MINPACK, finite-
  difference Jacobian) around ``solve_ivp`` (RK45, the same rtol/atol as
  freeflight's default integrator).
- `lmfit_fit`: lmfit's ``leastsq`` (MINPACK again) around the same residual.
- `aeroid_fit`: aeroid 0.5's ``identify`` (trust-region reflective), with its
  finite-difference path (``gradient="fd"``, adaptive RK45) or its JAX path
  (``"jax"``: fixed-step RK4 at the samples); aeroid takes the initial state as
  known, so it fits the four coefficients only.

Every function returns ``{"values": {name: value}, "sd": deg, "evaluations": n}``
with unknowns named as in freeflight (``C1``..``C4``, ``alpha0[flight]``...).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.integrate import solve_ivp

COEFFICIENTS = ("C1", "C2", "C3", "C4")
#: SciPy's integration tolerance: 1e-8, where its finite-difference Jacobians work
#: (freeflight integrates at its default 1e-6; both are scored against the exact
#: minimum of a 1e-12 integration).
RTOL = ATOL = 1e-8


#: Right-hand-side evaluations after which a trial integration counts as failed
#: (a wild trial point can otherwise creep along for hours before solve_ivp gives up;
#: a good one needs ~2,000).
MAX_EVALUATIONS = 100_000


class _Budget(Exception):
    pass


def _alpha(coef, y0, x, rtol=None):
    c1, c2, c3, c4 = coef
    calls = [0]

    def rhs(s, y):  # Eq. 2
        calls[0] += 1
        if calls[0] > MAX_EVALUATIONS:
            raise _Budget
        a, da = y
        return [da, -(c1 + c2 * a * a) * da - (c3 + c4 * a * a) * a]

    try:
        with np.errstate(all="ignore"):
            solution = solve_ivp(rhs, (0.0, float(x[-1])), y0, t_eval=x, rtol=rtol or RTOL, atol=rtol or ATOL)
    except _Budget:
        solution = None
    if solution is None or not solution.success or solution.y.shape[1] != len(x) or \
            not np.all(np.isfinite(solution.y[0])):
        return np.full(len(x), 1e6)  # a failed trial: a huge residual, never a result
    return solution.y[0]


class _Problem:
    """Shared coefficients, per-flight initial conditions (or known ones)."""

    def __init__(self, flights, start: dict, known_ic: dict | None, rtol: float | None = None):
        self.flights = list(flights)
        self.rtol = rtol
        self.known_ic = known_ic
        self.names = list(COEFFICIENTS)
        if known_ic is None:
            for f in self.flights:
                self.names += [f"alpha0[{f.name}]", f"dalpha0[{f.name}]"]
        self.theta0 = np.array([start[n] for n in self.names], dtype=float)
        self.evaluations = 0

    def residuals(self, theta):
        self.evaluations += 1
        out = []
        for i, f in enumerate(self.flights):
            if self.known_ic is None:
                y0 = theta[4 + 2 * i: 6 + 2 * i]
            else:
                y0 = [self.known_ic[f"alpha0[{f.name}]"], self.known_ic[f"dalpha0[{f.name}]"]]
            out.append(f.columns["alpha"] - _alpha(theta[:4], y0, f.x, self.rtol))
        return np.concatenate(out)

    def report(self, theta):
        r = self.residuals(theta)
        return {"values": dict(zip(self.names, map(float, theta))),
                "sd": math.sqrt(float(r @ r) / max(len(r) - len(theta), 1)), "evaluations": self.evaluations}


def scipy_fit(flights, start: dict, known_ic: dict | None = None, *, rtol: float | None = None,
              diff_step: float | None = None, tol: float = 1e-8) -> dict:
    """MINPACK Levenberg-Marquardt with finite differences: SciPy's defaults (and
    the integration at `RTOL`) unless given: the integration's ``rtol = atol``, the
    finite differences' relative step, and MINPACK's ``xtol = ftol``."""
    from scipy.optimize import least_squares

    problem = _Problem(flights, start, known_ic, rtol)
    solution = least_squares(problem.residuals, problem.theta0, method="lm", xtol=tol, ftol=tol, diff_step=diff_step)
    out = problem.report(solution.x)
    out["converged"] = bool(solution.success)
    out["settings"] = {"rtol": rtol or RTOL, "diff_step": diff_step, "tol": tol}
    return out


#: SciPy settings that reach freeflight's accuracy, cheapest first (measured on the
#: B1 flight from freeflight's data-based start, 2026-12-24: 2.8e-4 and 2.2e-5 from
#: the exact minimum, against 2.7e-2 at the defaults): the finite differences need
#: a step well above the integration's error, and MINPACK tighter stopping.
TUNED = ({"rtol": 1e-10, "diff_step": 1e-6, "tol": 1e-12}, {"rtol": 1e-11, "diff_step": 1e-7, "tol": 1e-12},
         {"rtol": 1e-12, "diff_step": 1e-7, "tol": 1e-12})


def scipy_at_accuracy(flights, start: dict, known_ic: dict | None, distance, target: float) -> dict:
    """`scipy_fit` at the first of the `TUNED` settings whose fit comes within
    `target` of the exact minimum (``distance(values)``), with its wall time
    (``"s"``); the last one tried, with ``"reached": False``, where none does."""
    import time

    for settings in TUNED:
        began = time.perf_counter()
        out = scipy_fit(flights, start, known_ic, **settings)
        out["s"] = time.perf_counter() - began
        out["reached"] = bool(out["converged"] and distance(out["values"]) <= target)
        if out["reached"]:
            break
    return out


def lmfit_fit(flights, start: dict, known_ic: dict | None = None) -> dict:
    """lmfit ``leastsq`` (MINPACK) with finite differences."""
    import lmfit

    problem = _Problem(flights, start, known_ic)
    keys = [n.replace("[", "_").replace("]", "") for n in problem.names]  # lmfit names are identifiers
    parameters = lmfit.Parameters()
    for key, value in zip(keys, problem.theta0):
        parameters.add(key, value=value)

    def residual(p):
        return problem.residuals(np.array([p[k].value for k in keys]))

    result = lmfit.minimize(residual, parameters, method="leastsq")
    out = problem.report(np.array([result.params[k].value for k in keys]))
    out["converged"] = bool(result.success)
    return out


def aeroid_fit(flight, start: dict, known_ic: dict, gradient: str = "fd") -> dict:
    """aeroid ``identify`` of C1..C4 with the initial state known (x taken as time)."""
    import aeroid

    def dynamics(t, x, u, p):  # Eq. 2; plain arithmetic works for NumPy and JAX alike
        a, da = x[0], x[1]
        return [da, -(p["C1"] + p["C2"] * a * a) * da - (p["C3"] + p["C4"] * a * a) * a]

    model = aeroid.Model(states=("alpha", "dalpha"), controls=(), parameters={c: start[c] for c in COEFFICIENTS},
                         dynamics=dynamics, outputs=("alpha",), measurement=lambda t, x, u, p: [x[0]], name="eq2")
    data = aeroid.FlightData(time=flight.x, channels={"alpha": flight.columns["alpha"]})
    x0 = [known_ic[f"alpha0[{flight.name}]"], known_ic[f"dalpha0[{flight.name}]"]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = aeroid.identify(model, data, list(COEFFICIENTS), gradient=gradient, x0=x0)
    values = {c: float(result.parameters[c]) for c in COEFFICIENTS}
    r = flight.columns["alpha"] - _alpha([values[c] for c in COEFFICIENTS], x0, flight.x)
    return {"values": values, "sd": math.sqrt(float(r @ r) / (len(r) - 4)), "evaluations": None, "converged": True}
