"""B4: robustness, the paper's claim: how often do the corrections reach the minimum?

Random starts (every unknown drawn uniformly within +/-20% or +/-50% of the truth)
on the paper's case 1 (one tricyclic flight, exact data, 9 unknowns) and case 2
(four Gemini flights, 0.74 deg noise, 12 unknowns). For every start, every variant:

- Jacobian: forward-mode sensitivities, or one-sided finite differences with
  relative steps 1e-3, 1e-6, 1e-8 (``dtheta = h |theta|``);
- solver: freeflight's Levenberg-Marquardt (scaled unknowns, damping), or the
  paper's plain Gauss-Newton (full corrections).

A start succeeds when the solver reports convergence and every unknown ends within
1% of its standard error (or 1e-4 relative) of the minimum found from the truth, at
a sum of squares no larger. All starts of a variant queue through the one
differential-corrections core (`freeflight._corrections`, each start its own member,
flights integrated each with its own steps). Integration tolerance 1e-6 by default,
as in the measurements quoted in the issue.

Two rates per variant:

- "as given": the corrections from the random start alone (the paper's claim);
- "with restart": what `freeflight.fit(guess=start)` does (``restart=True``): the
  data-based start (Eq. A2 and the frequency estimates) is fitted beside the guess,
  with the same Jacobian and solver, and the better fit is kept (`policy.better_minimum`):
  a start that does not integrate, does not converge, or converges elsewhere (a
  local minimum, a biased finite-difference stationary point) succeeds when the fit
  from the data-based start reaches the minimum. That start is the same point for
  every random start, so it is run once per variant. (Before issue 17 a start that
  converged elsewhere was kept; the tables measured then count it as a failure.)

Usage: ``python benchmarks/b4_robustness.py [--starts 200] [--rtol 1e-6] [--quick]``
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

# Both CPU cores as two devices (the batch of starts is sharded over them); the
# flag must be set before JAX is imported.
if "--devices" in os.sys.argv:
    _count = os.sys.argv[os.sys.argv.index("--devices") + 1]
else:
    _count = "2"
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={_count}"

import equinox as eqx
import jax
import numpy as np

import _common as C
import freeflight as ff
from freeflight import _corrections, _policy
from freeflight._evaluate import Evaluation

JACOBIANS = ("forward", 1e-3, 1e-6, 1e-8)
#: Termination of the corrections (scaled unknowns): stricter than the policy's
#: 1e-5, so that "reached the minimum" is decided by the tolerance below, not by
#: where a solver happened to stop.
TERMINATION = 1e-8
SOLVERS = (("levenberg-marquardt", "levenberg-marquardt"), ("plain gauss-newton", "gauss-newton"))


def strict(name):
    """The policy's solver `name` with the stricter termination."""
    solver = _policy.solver(name)
    return eqx.tree_at(lambda s: (s.rtol, s.atol), solver, (TERMINATION, TERMINATION))


def cases():
    case1 = ("case 1 (tricyclic)", "tricyclic", C.problems.tricyclic_flight(),
             {**C.problems.TRICYCLIC, **{f"{k}[case1]": v for k, v in C.problems.TRICYCLIC_IC.items()}})
    gemini = dict(C.GEMINI)
    for name, (a0, da0) in C.problems.GEMINI_FLIGHTS.items():
        gemini[f"alpha0[{name}]"], gemini[f"dalpha0[{name}]"] = a0, da0
    case2 = ("case 2 (Gemini, 4 flights)", "pitch-cubic", C.problems.gemini_flights(seed=0), gemini)
    return [case1, case2]


def solve(problem, jacobian, solver, starts, max_iterations):
    """Every start (B, p) of one problem its own member, queued through the core on
    every device; ``{"theta", "status", "residuals", "iterations"}`` arrays in order."""
    corrections = _corrections.Corrections(Evaluation(problem.model, problem.integrator.program, jacobian=jacobian),
                                           strict(solver), slots=8, window=8, max_steps=max_iterations)
    members = [problem.member(s) for s in starts]
    out = _corrections.run(corrections, range(len(starts)), lambda ids: _corrections.stack([members[i] for i in ids]),
                           devices=jax.devices())
    rows = [out[i] for i in range(len(starts))]
    return {"theta": np.stack([r.theta for r in rows]), "status": np.array([int(r.status) for r in rows]),
            "residuals": np.stack([r.residuals for r in rows]),
            "iterations": np.array([max(int(r.count) - 1, 0) for r in rows])}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=200)
    parser.add_argument("--rtol", type=float, default=1e-6, help="integration rtol = atol")
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--quick", action="store_true", help="40 starts")
    parser.add_argument("--devices", type=int, default=2, help="host devices (CPU cores) to shard the starts over")
    args = parser.parse_args(argv)
    n_starts = 40 if args.quick else args.starts
    warnings.simplefilter("ignore")
    integrator = ff.Integrator(rtol=args.rtol, atol=args.rtol)
    rows = []
    for label, model_name, flights, truth in cases():
        model = ff.models.get(model_name)
        problem = ff.Problem.build(model, flights, integrator=integrator)
        names = problem.free
        truth_vector = np.array([truth[n] for n in names])
        reference = ff.fit(model, flights, guess=truth, solver="levenberg-marquardt", integrator=integrator)
        minimum = np.array([reference.parameters[n].value for n in names])
        stderr = np.sqrt(np.clip(np.diag(reference.covariance), 0, None))
        # Within 1% of a standard error, or (exact data: no noise to set a scale)
        # 1e-4 of the value; and no worse a fit than the reference.
        tolerance = np.maximum(0.01 * stderr, 1e-4 * np.abs(minimum))
        best_ssr = reference.ssr
        own = ff.fit(model, flights, integrator=integrator)  # freeflight's data-based start, default solver
        own_ok = own.converged and bool(np.all(np.abs(own.free_values - minimum) <= tolerance))
        own_ok = own_ok and own.ssr <= best_ssr * (1 + 1e-6) + 1e-12
        print(f"{label}: {len(names)} unknowns; freeflight's own start reaches the minimum: {own_ok}", flush=True)
        data_start = problem.starting_values(None)[None]

        def success(out):
            ssr = np.sum(out["residuals"] ** 2, axis=1)
            converged = out["status"] == 0
            reached = (converged & np.all(np.abs(out["theta"] - minimum) <= tolerance, axis=1)
                       & (ssr <= best_ssr * (1 + 1e-6) + 1e-12))
            return converged, reached

        for spread in (0.2, 0.5):
            rng = np.random.default_rng(int(spread * 100))
            starts = truth_vector * (1 + rng.uniform(-spread, spread, (n_starts, len(names))))
            for solver, name in SOLVERS:
                for jacobian in JACOBIANS:
                    began = time.perf_counter()
                    out = solve(problem, jacobian, name, starts, args.max_iterations)
                    seconds = time.perf_counter() - began
                    converged, reached = success(out)
                    _, restart_reaches = success(solve(problem, jacobian, name, data_start, args.max_iterations))
                    # fit(guess=start) also fits the data-based start and keeps the better:
                    # a fit that reaches the minimum beats one that converged elsewhere
                    with_restart = reached | bool(restart_reaches[0])
                    statuses = {_corrections.STATUS[k]: int(np.sum(out["status"] == k))
                                for k in range(len(_corrections.STATUS))}
                    elsewhere = converged & ~reached
                    distance = np.max(np.abs(out["theta"] - minimum) / np.where(stderr > 0, stderr, 1.0), axis=1)
                    row = {"case": label, "spread": f"+/-{spread:.0%}", "solver": solver,
                           "jacobian": "forward mode" if jacobian == "forward" else f"FD h={jacobian:g}",
                           "starts": n_starts, "reached_minimum": int(reached.sum()),
                           "rate": float(reached.mean()), "with_restart": int(with_restart.sum()),
                           "rate_with_restart": float(with_restart.mean()),
                           "reported_converged": int(converged.sum()),
                           "converged_elsewhere": int(elsewhere.sum()),
                           "elsewhere_median_stderr": float(np.median(distance[elsewhere])) if elsewhere.any()
                           else float("nan"),
                           "statuses": statuses,
                           "median_iterations": float(np.median(out["iterations"][reached])) if reached.any()
                           else float("nan"), "seconds": seconds}
                    rows.append(row)
                    print(f"  {row['spread']:>6s} {solver:20s} {row['jacobian']:14s} "
                          f"{row['reached_minimum']:4d}/{n_starts} ({row['rate']:.0%}), with restart "
                          f"{row['with_restart']}/{n_starts} ({row['rate_with_restart']:.0%}); "
                          f"{elsewhere.sum()} converged elsewhere (median {row['elsewhere_median_stderr']:.2g} "
                          f"stderr off), {statuses}, {seconds:.1f} s", flush=True)
        rows.append({"case": label, "spread": "data-based", "solver": f"freeflight fit ({own.solver})",
                     "jacobian": "forward mode", "starts": 1, "reached_minimum": int(own_ok), "rate": float(own_ok),
                     "with_restart": int(own_ok), "rate_with_restart": float(own_ok),
                     "reported_converged": int(own.converged), "converged_elsewhere": int(own.converged and not own_ok),
                     "median_iterations": float(own.iterations),
                     "seconds": float("nan")})
    columns = ["case", "spread", "solver", "jacobian", "starts", "reached_minimum", "rate", "with_restart",
               "rate_with_restart", "converged_elsewhere", "elsewhere_median_stderr", "median_iterations"]
    print(C.table(rows, columns, "B4: random starts reaching the minimum (goal: >= 99% at +/-20%, >= 95% at "
                                 "+/-50%)"))
    path = C.write("b4_robustness", {"rows": rows, "integration_rtol": args.rtol, "starts": n_starts,
                                    "devices": len(jax.devices()),
                                    "max_iterations": args.max_iterations})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
