"""B1: one flight of Eq. 2, freeflight against SciPy, lmfit and aeroid on the same data.

Two problems on one flight (Gemini coefficients, run575's initial state, 24
stations over 200 ft, 0.1 deg noise), every tool starting from the same values:

- 6 unknowns (C1..C4, alpha0, dalpha0): freeflight, SciPy, lmfit, from every
  unknown 20% off the truth and from freeflight's data-based (Eq. A2) start;
- 4 unknowns, initial state known (what aeroid can fit), 20% off: all of them,
  aeroid with its finite-difference and its JAX path.

SciPy is run twice: at its defaults (the integration at `peers.RTOL`), and at the
cheapest of `peers.TUNED` (tighter integration, a larger finite-difference step,
tighter MINPACK stopping) whose fit comes as close to the exact minimum as
freeflight's `fit`: the issue's "at equal accuracy" (`speedup_vs_scipy_equal_accuracy`;
NaN where no setting reaches it).

Reported: time per fit after compilation (median of at least 3 calls and 1 s of
them; `fit` with the default solver sampled before and after the peers of its
case), compile time (first call minus a later one), coefficients, sd, and the
largest relative distance of C1..C4 from the exact least-squares minimum
(freeflight at integration tolerance 1e-12). Then a fresh process's import +
compile + first fit, without and with the persistent compilation cache
(`freeflight.enable_compilation_cache`): the median of three rounds.

Usage: ``python benchmarks/b1_single_flight.py [--repeats 3] [--quick] [--fresh-rounds 3]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

import optimistix as optx

import _common as C
import freeflight as ff
import peers

MODEL = "pitch-cubic"
TIGHT = ff.Integrator(rtol=1e-12, atol=1e-12)


def freeflight_values(result, flight) -> dict:
    return {**result.values_of(flight.name)}


def free_part(start: dict, fix: dict | None) -> dict:
    return {k: v for k, v in start.items() if not fix or k not in fix}


def exact_minimum(flight, start, fix=None):
    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)
    return ff.fit(MODEL, flight, guess=free_part(start, fix), fix=fix, integrator=TIGHT, solver=solver,
                  max_iterations=100)


def distance(values: dict, exact: dict) -> float:
    return max(abs(values[c] - exact[c]) / abs(exact[c]) for c in C.COEFFICIENTS)


def fresh_process(csv: str, cache: str | None, call: str) -> dict:
    """Import + compile + first fit (default starting values) in a new process;
    `call` is ``"fit"`` or ``"fit_batch"``."""
    code = f"""
import time, json, warnings
t0 = time.perf_counter()
import freeflight as ff  # the cache: FREEFLIGHT_CACHE below
t1 = time.perf_counter()
warnings.simplefilter("ignore")
r = ff.{call}("pitch-cubic", ff.read_flights({csv!r}))
t2 = time.perf_counter()
print(json.dumps({{"import_s": t1 - t0, "first_fit_s": t2 - t1, "total_s": t2 - t0}}))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"),
                               "FREEFLIGHT_CACHE": cache or "off"})
    if done.returncode:
        raise RuntimeError(done.stderr[-2000:])
    return {"call": call, **json.loads(done.stdout.strip().splitlines()[-1])}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="one timed repeat of the slow peers")
    parser.add_argument("--fresh-rounds", type=int, default=3, help="fresh processes per row (median reported)")
    args = parser.parse_args(argv)
    slow_repeats = 1 if args.quick else args.repeats
    warnings.simplefilter("ignore", ff.IdentifiabilityWarning)

    flight = C.b1_flight()
    truth = {**C.GEMINI, "alpha0[b1]": C.B1_IC["alpha0"], "dalpha0[b1]": C.B1_IC["dalpha0"]}
    known = {"alpha0[b1]": C.B1_IC["alpha0"], "dalpha0[b1]": C.B1_IC["dalpha0"]}
    problem = ff.Problem.build(ff.models.get(MODEL), flight)
    starts = {"20% off": C.offset(truth, 0.2),
              "data-based": dict(zip(problem.free, map(float, problem.starting_values())))}
    exact6 = freeflight_values(exact_minimum(flight, truth), flight)
    exact4 = freeflight_values(exact_minimum(flight, truth, fix=known), flight)
    rows = []

    def record(tool, unknowns, start_label, values, sd, wall, cpu, compile_s, exact, note=""):
        row = {"tool": tool, "unknowns": unknowns, "start": start_label, "s_per_fit": wall, "cpu_s_per_fit": cpu,
               "compile_s": compile_s, "sd_deg": sd, "max_rel_from_minimum": distance(values, exact), "note": note,
               **{c: values[c] for c in C.COEFFICIENTS}}
        rows.append(row)
        print(f"  {tool:38s} {unknowns} unknowns, {start_label:10s}: {wall:8.4f} s/fit  sd {sd:.5f}  "
              f"rel. distance from minimum {row['max_rel_from_minimum']:.1e}", flush=True)

    cases = [(6, None, exact6, label, start) for label, start in starts.items()]
    cases.append((4, known, exact4, "20% off", starts["20% off"]))
    for unknowns, fix, exact, label, start in cases:
        # freeflight: `fit` (data checks, starting-value heuristics, solve, result)
        # with its default solver and with Levenberg-Marquardt; the compiled solve
        # alone (`solve` from a built Problem); `fit_batch` of this one flight.
        # `fit` with the default solver is timed before and after the peers, and its
        # row is the median of both (the machine is shared: its speed drifts over
        # the minutes a case takes).
        # restart=False (rescue=False for the batch): the corrections from this start
        # alone, as SciPy and lmfit get it; by default a guess is also fitted from the
        # data-based start beside it (issue 17), which costs a second solve.
        guess = free_part(start, fix)
        headline = {}
        for solver in ("auto", "levenberg-marquardt"):
            began = time.perf_counter()
            ff.fit(MODEL, flight, guess=guess, fix=fix, solver=solver, restart=False)
            first = time.perf_counter() - began
            result, walls, cpus = C.sampled(lambda: ff.fit(MODEL, flight, guess=guess, fix=fix, solver=solver, restart=False),
                                            args.repeats)
            wall = statistics.median(walls)
            if solver == "auto":
                headline = dict(result=result, walls=walls, cpus=cpus, compile_s=max(first - wall, 0.0))
                continue
            record(f"freeflight fit ({solver})", unknowns, label, freeflight_values(result, flight), result.sd, wall,
                   statistics.median(cpus), max(first - wall, 0.0), exact, f"forward mode; {result.solver}, "
                   f"{result.status}")
        built = ff.Problem.build(ff.models.get(MODEL), flight, fix=fix)
        theta0 = built.starting_values(guess)
        result, wall, cpu = C.timed(lambda: ff.solve(built, theta0, solver="levenberg-marquardt"), args.repeats)
        record("freeflight solve (compiled part)", unknowns, label, freeflight_values(result, flight), result.sd,
               wall, cpu, 0.0, exact, "levenberg-marquardt, without the host-side start heuristics and checks")
        base_guess = {k.split("[")[0]: v for k, v in guess.items()}
        base_fix = {k.split("[")[0]: v for k, v in (fix or {}).items()}
        began = time.perf_counter()
        ff.fit_batch(MODEL, [flight], guess=base_guess, fix=base_fix, rescue=False)
        first = time.perf_counter() - began
        batch, wall, cpu = C.timed(lambda: ff.fit_batch(MODEL, [flight], guess=base_guess, fix=base_fix, rescue=False),
                                   args.repeats)
        values = {**dict(zip(batch.free, batch.best[0])), **{k: float(v[0]) for k, v in batch.fixed.items()}}
        record("freeflight fit_batch (N = 1)", unknowns, label, values, float(batch.sd[0]), wall, cpu,
               max(first - wall, 0.0), exact, f"batched Levenberg-Marquardt, {batch.status[0]}")

        known_ic = fix
        out, wall, cpu = C.timed(lambda: peers.scipy_fit([flight], start, known_ic), slow_repeats)
        record("scipy least_squares lm", unknowns, label, out["values"], out["sd"], wall, cpu, 0.0, exact,
               f"finite differences, {out['evaluations']} residual evaluations, success={out['converged']}")
        # SciPy at freeflight's accuracy: the cheapest of peers.TUNED whose fit comes as
        # close to the exact minimum as freeflight's `fit` (timed once, in the search).
        target = distance(freeflight_values(headline["result"], flight), exact)
        out = peers.scipy_at_accuracy([flight], start, known_ic, lambda v: distance(v, exact), target)
        settings = ", ".join(f"{k} {v:g}" for k, v in out["settings"].items())
        record("scipy least_squares lm, freeflight's accuracy", unknowns, label, out["values"], out["sd"], out["s"],
               float("nan"), 0.0, exact, f"{settings}; {out['evaluations']} residual evaluations, success="
               f"{out['converged']}" + ("" if out["reached"] else f"; does not reach {target:.1e}"))
        out, wall, cpu = C.timed(lambda: peers.lmfit_fit([flight], start, known_ic), slow_repeats)
        record("lmfit leastsq", unknowns, label, out["values"], out["sd"], wall, cpu, 0.0, exact,
               f"finite differences, {out['evaluations']} residual evaluations, success={out['converged']}")
        result, walls, cpus = C.sampled(lambda: ff.fit(MODEL, flight, guess=guess, fix=fix, restart=False), args.repeats)
        walls, cpus = headline["walls"] + walls, headline["cpus"] + cpus
        record("freeflight fit (auto)", unknowns, label, freeflight_values(result, flight), result.sd,
               statistics.median(walls), statistics.median(cpus), headline["compile_s"], exact,
               f"forward mode; {result.solver}, {result.status}; timed before and after the peers")

    start = starts["20% off"]
    for gradient in ("fd", "jax"):
        began = time.perf_counter()
        peers.aeroid_fit(flight, start, known, gradient)
        first = time.perf_counter() - began
        out, wall, cpu = C.timed(lambda: peers.aeroid_fit(flight, start, known, gradient), slow_repeats)
        note = "adaptive RK45, finite differences" if gradient == "fd" else "fixed-step RK4 at the stations, JAX"
        record(f"aeroid identify ({gradient})", 4, "20% off", out["values"], out["sd"], wall, cpu,
               max(first - wall, 0.0) if gradient == "jax" else 0.0, exact4, note)

    scipy_time = {(r["unknowns"], r["start"]): r["s_per_fit"] for r in rows if r["tool"] == "scipy least_squares lm"}
    tuned = {(r["unknowns"], r["start"]): r for r in rows if r["tool"].startswith("scipy least_squares lm, ")}
    for row in rows:
        row["speedup_vs_scipy"] = scipy_time[row["unknowns"], row["start"]] / row["s_per_fit"]
        peer = tuned.get((row["unknowns"], row["start"]))
        reached = peer is not None and "does not reach" not in peer["note"]
        row["speedup_vs_scipy_equal_accuracy"] = peer["s_per_fit"] / row["s_per_fit"] if reached else float("nan")

    with tempfile.TemporaryDirectory() as folder:
        csv = os.path.join(folder, "b1.csv")
        ff.write_flights(ff.Flights([flight]), csv)
        fresh = []
        for call in ("fit", "fit_batch"):
            # Three rounds, each with a new cache folder; each row is the median
            # round (by total time), with the range of the totals.
            runs = {"no cache": [], "cache, first process": [], "cache, second process": []}
            for round_ in range(args.fresh_rounds):
                cache = os.path.join(folder, f"cache-{call}-{round_}")
                for label, folder_used in (("no cache", None), ("cache, first process", cache),
                                           ("cache, second process", cache)):
                    runs[label].append(fresh_process(csv, folder_used, call))
            for label, measured in runs.items():
                if not measured:  # --fresh-rounds 0
                    continue
                measured = sorted(measured, key=lambda m: m["total_s"])
                fresh.append({"process": label, **measured[len(measured) // 2],
                              "total_min_s": measured[0]["total_s"], "total_max_s": measured[-1]["total_s"],
                              "rounds": measured})

    columns = ["tool", "unknowns", "start", "s_per_fit", "speedup_vs_scipy", "speedup_vs_scipy_equal_accuracy",
               "compile_s", "sd_deg", "max_rel_from_minimum",
               "C1", "C2", "C3", "C4"]
    print(C.table(rows, columns, "B1: one flight, Eq. 2"))
    print()
    if fresh:
            print(C.table(fresh, ["call", "process", "import_s", "first_fit_s", "total_s", "total_min_s", "total_max_s"],
                      f"B1: fresh process, import + compile + first fit (default starting values), median of "
                      f"{args.fresh_rounds}"))
    path = C.write("b1_single_flight", {"rows": rows, "fresh_process": fresh, "exact_minimum_6": exact6,
                                       "exact_minimum_4": exact4, "starts": starts, "truth": truth,
                                       "repeats": args.repeats, "slow_repeats": slow_repeats})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
