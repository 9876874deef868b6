"""B2: the paper's case 2, four Gemini flights fitted together (12 unknowns).

C1..C4 shared by the four flights plus each flight's alpha0, dalpha0; data from the
exact Eq. 2 trajectories with the paper's 0.74 deg noise (`tests/problems.py`).
freeflight against SciPy's MINPACK Levenberg-Marquardt with finite differences,
both from the same start (every unknown 20% off the truth); freeflight also from
its own data-based start.

Usage: ``python benchmarks/b2_gemini.py [--repeats 5] [--quick]``
"""

from __future__ import annotations

import argparse
import time
import warnings

import optimistix as optx

import _common as C
import freeflight as ff
import peers

MODEL = "pitch-cubic"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="one timed SciPy fit")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", ff.IdentifiabilityWarning)

    flights = C.problems.gemini_flights(seed=0)
    truth = dict(C.GEMINI)
    for name, (a0, da0) in C.problems.GEMINI_FLIGHTS.items():
        truth[f"alpha0[{name}]"], truth[f"dalpha0[{name}]"] = a0, da0
    start = C.offset(truth, 0.2)
    exact = ff.fit(MODEL, flights, guess=start, integrator=ff.Integrator(rtol=1e-12, atol=1e-12),
                   solver=optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12), max_iterations=500).values
    rows = []

    def record(tool, values, sd, wall, cpu, compile_s, note):
        rel = max(abs(values[c] - exact[c]) / abs(exact[c]) for c in C.COEFFICIENTS)
        rows.append({"tool": tool, "s_per_fit": wall, "cpu_s_per_fit": cpu, "compile_s": compile_s, "sd_deg": sd,
                     "max_rel_from_minimum": rel, "note": note, **{c: values[c] for c in C.COEFFICIENTS}})
        print(f"  {tool:36s} {wall:8.4f} s/fit  sd {sd:.4f}  rel. distance from minimum {rel:.1e}", flush=True)

    for label, guess in (("freeflight fit (same start)", start), ("freeflight fit (its own start)", None)):
        began = time.perf_counter()
        ff.fit(MODEL, flights, guess=guess, restart=False)  # the corrections from this start alone, as the peers
        first = time.perf_counter() - began
        result, wall, cpu = C.timed(lambda: ff.fit(MODEL, flights, guess=guess, restart=False), args.repeats)
        record(label, result.values, result.sd, wall, cpu, max(first - wall, 0.0),
               f"{result.solver}, {result.iterations} iterations")
    problem = ff.Problem.build(ff.models.get(MODEL), flights)
    theta0 = problem.starting_values(start)
    result, wall, cpu = C.timed(lambda: ff.solve(problem, theta0), args.repeats)
    record("freeflight solve (compiled part)", result.values, result.sd, wall, cpu, 0.0,
           "without the host-side start heuristics and checks")
    out, wall, cpu = C.timed(lambda: peers.scipy_fit(flights, start), 1 if args.quick else min(args.repeats, 3))
    record("scipy least_squares lm", out["values"], out["sd"], wall, cpu, 0.0,
           f"finite differences, {out['evaluations']} residual evaluations")
    scipy = rows[-1]["s_per_fit"]
    for row in rows:
        row["speedup_vs_scipy"] = scipy / row["s_per_fit"]

    columns = ["tool", "s_per_fit", "speedup_vs_scipy", "compile_s", "sd_deg", "max_rel_from_minimum",
               "C1", "C2", "C3", "C4"]
    print(C.table(rows, columns, "B2: four Gemini flights, 12 unknowns (goal: < 50 ms after compilation)"))
    path = C.write("b2_gemini", {"rows": rows, "exact_minimum": exact, "start": start, "truth": truth,
                                "repeats": args.repeats})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
