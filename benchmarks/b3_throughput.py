"""B3: batch throughput, N independent Eq. 2 flights fitted by `freeflight.fit_batch`.

Each N and campaign runs in its own process (peak memory is a per-process figure:
RSS, which sees XLA's buffers where tracemalloc would not), the two campaigns
alternating: the flights are generated (a NumPy RK4, not timed), the batch program
is compiled on a first batch, then the full batch is timed from flights to results,
starting values included. Flights (`_common.CAMPAIGNS`): coefficients 10% around the
Gemini truth, 24 stations over 5-200 ft, 6 unknowns each; *homogeneous*: amplitudes
3-15 deg, 0.1 deg noise; *heterogeneous*: amplitudes 4-18 deg, 0.3 deg noise (more
iterations, a tail of slow flights). Side by side, what a user would otherwise
write: a loop of `freeflight.fit` (40 flights) and a loop of SciPy's
Levenberg-Marquardt with finite differences (5 flights), from the same starting
values.

The floor: the floating-point work of the forward-mode integrations of one fit,

    evaluations x steps x stages x (RHS + p tangent JVPs + RK update) flops,

with the steps of one flight's Tsit5 integration (the default rtol = atol) measured and
the evaluations per fit taken from the run (iterations + the two Eq. A2
candidates, one of which is the start). In time,
the floor is those flops at the machine's float64 matrix-product rate (measured in
the same run); `times_floor` says how far the batch is from it.

Rows: one process on one CPU device (the plain call), and on two (every core a
device, `freeflight.use_cpu_cores(2)`); optionally (``--processes 2``) two
processes, each pinned to one core and fitting half of the flights, started
together after compiling.

Usage: ``python benchmarks/b3_throughput.py [--sizes 1 10 100 1000 10000] [--devices 1 2] [--processes 1]
[--campaigns homogeneous heterogeneous] [--chunk N] [--quick]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

import _common as C

#: Flops of Eq. 2's right-hand side (a^2, C2 a^2, + C1, x da, C4 a^2, + C3, x a, +, -)
#: and of its JVP along one tangent (the linearised RHS: products and sums).
RHS_FLOPS, JVP_FLOPS = 9, 14
#: Tsit5: 6 new stage evaluations per step (first same as last); the update and the
#: error estimate combine 7 stages of every state and tangent (2 flops each).
STAGES, COMBINATIONS = 6, 2 * 7 * 2


def flops_per_evaluation(steps: int, states: int = 2, unknowns: int = 6) -> int:
    per_stage = RHS_FLOPS + unknowns * JVP_FLOPS
    update = COMBINATIONS * states * (1 + unknowns)
    return steps * (STAGES * per_stage + update)


def one_flight_steps() -> int:
    """Tsit5 steps (accepted + rejected) of one B3-like flight at the default
    integrator tolerance (`freeflight.Integrator()`, which `fit_batch` uses)."""
    import diffrax
    import jax.numpy as jnp

    import freeflight as ff

    tolerance = ff.Integrator()

    g = C.GEMINI

    def rhs(x, y, args):
        a, da = y[0], y[1]
        return jnp.stack([da, -(g["C1"] + g["C2"] * a * a) * da - (g["C3"] + g["C4"] * a * a) * a])

    solution = diffrax.diffeqsolve(diffrax.ODETerm(rhs), diffrax.Tsit5(), 0.0, 200.0, None, jnp.array([10.0, 0.1]),
                                   saveat=diffrax.SaveAt(ts=jnp.linspace(5.0, 200.0, 24)),
                                   stepsize_controller=diffrax.PIDController(rtol=tolerance.rtol, atol=tolerance.atol))
    return int(solution.stats["num_steps"])


def matmul_gflops(size: int = 1500, repeats: int = 5) -> float:
    """The machine's float64 rate on a dense matrix product (NumPy's BLAS, every
    core): the yardstick that turns the floor's flops into seconds."""
    a = np.random.default_rng(0).normal(size=(size, size))
    a @ a
    best = min(_seconds(lambda: a @ a) for _ in range(repeats))
    return 2 * size**3 / best / 1e9


def _seconds(function) -> float:
    began = time.perf_counter()
    function()
    return time.perf_counter() - began


def worker(n: int, chunk: int | None, seed: int, part: int = 0, parts: int = 1, barrier: str | None = None,
           devices: int = 1, campaign: str = "homogeneous") -> dict:
    """Fit flights ``part::parts`` of the N generated (all of them for one process)
    on `devices` CPU devices (`freeflight.use_cpu_cores`).

    With several processes each is pinned to its own core before JAX starts, and
    they start fitting together once every one has compiled (`barrier`: a folder
    where each announces it is ready and waits for ``go``)."""
    import warnings

    if parts > 1:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[part % len(os.sched_getaffinity(0))]})
    import freeflight as ff

    if devices > 1:
        ff.use_cpu_cores(devices)
    import jax

    warnings.simplefilter("ignore")
    flights, truth = C.monte_carlo(n, seed=seed, campaign=campaign)
    flights, truth = flights[part::parts], truth[part::parts]
    devices = len(jax.devices())
    from freeflight._batch import DEFAULT_CHUNK, DEFAULT_CHUNK_ACCELERATOR  # not imported by `import freeflight`

    per_call = chunk or DEFAULT_CHUNK.get(jax.devices()[0].platform, DEFAULT_CHUNK_ACCELERATOR)
    warm = min(len(flights), per_call * devices)
    began = time.perf_counter()
    ff.fit_batch("pitch-cubic", flights[:warm], chunk_size=chunk)  # compiles the chunk shape
    ff.Problem.build(ff.models.get("pitch-cubic"), flights[:1]).starting_values()  # and a rescue's start
    compile_and_first = time.perf_counter() - began
    if barrier:
        open(os.path.join(barrier, f"ready{part}"), "w").close()
        while not os.path.exists(os.path.join(barrier, "go")):
            time.sleep(0.001)
    start_time = time.time()
    wall, cpu = time.perf_counter(), time.process_time()
    result = ff.fit_batch("pitch-cubic", flights, chunk_size=chunk)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    ok = result.converged
    pull = np.abs(result.values[ok] - truth[ok]) / result.stderr[ok]
    return {
        "n": len(flights), "devices": devices, "chunk_size": result.info["chunk_size"], "seconds": wall,
        "cpu_seconds": cpu, "fits_per_second": len(flights) / wall, "peak_rss_mb": C.peak_rss_mb(),
        "converged": int(ok.sum()), "median_iterations": float(np.median(result.iterations)),
        "max_iterations": int(result.iterations.max()), "mean_iterations": float(np.mean(result.iterations)),
        "mean_steps": float(np.mean(result.steps)), "campaign": campaign, "calls": result.info["chunks"],
        "modes": sorted(set(result.info["modes"])), "rescued": result.info["rescued"],
        "warm_up_s": compile_and_first, "within_3_stderr": float(np.mean(pull < 3)) if pull.size else float("nan"),
        "start_time": start_time, "end_time": start_time + wall,
    }


def run_processes(n: int, processes: int, devices: int, chunk: int | None, seed: int,
                  campaign: str = "homogeneous") -> dict:
    """One B3 row: `processes` worker processes (each pinned to a core when there
    are several) fitting their shares of the same N flights side by side; the
    time is from their common start to the last one's end."""
    import tempfile

    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as barrier:
        running = []
        for part in range(processes):
            command = [sys.executable, __file__, "--worker", str(n), "--seed", str(seed), "--part", str(part),
                       "--parts", str(processes), "--barrier", barrier, "--devices", str(devices),
                       "--campaigns", campaign]
            if chunk:
                command += ["--chunk", str(chunk)]
            running.append(subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                            env=env))
        while not all(os.path.exists(os.path.join(barrier, f"ready{i}")) for i in range(processes)):
            if any(p.poll() not in (None, 0) for p in running):
                break
            time.sleep(0.01)
        open(os.path.join(barrier, "go"), "w").close()
        parts = []
        for p in running:
            out, err = p.communicate()
            if p.returncode:
                print(err[-3000:], file=sys.stderr)
                raise SystemExit(f"B3 worker for N = {n} failed")
            parts.append(json.loads(out.strip().splitlines()[-1]))
    wall = max(r["end_time"] for r in parts) - min(r["start_time"] for r in parts)
    weights = np.array([r["n"] for r in parts], dtype=float) / n
    row = {
        "n": n, "campaign": campaign, "processes": processes, "devices": devices,
        "chunk_size": parts[0]["chunk_size"], "seconds": wall,
        "cpu_seconds": sum(r["cpu_seconds"] for r in parts), "fits_per_second": n / wall,
        "peak_rss_mb": sum(r["peak_rss_mb"] for r in parts), "converged": sum(r["converged"] for r in parts),
        "median_iterations": float(np.median([r["median_iterations"] for r in parts])),
        "max_iterations": max(r["max_iterations"] for r in parts),
        "mean_iterations": float(np.dot(weights, [r["mean_iterations"] for r in parts])),
        "mean_steps": float(np.dot(weights, [r["mean_steps"] for r in parts])),
        "modes": sorted({m for r in parts for m in r["modes"]}), "rescued": sum(r["rescued"] for r in parts),
        "warm_up_s": max(r["warm_up_s"] for r in parts),
        "within_3_stderr": float(np.dot(weights, [r["within_3_stderr"] for r in parts])),
        "per_process_seconds": [r["seconds"] for r in parts],
    }
    return row


def loops(n_fit: int = 40, n_scipy: int = 5, seed: int = 0) -> dict:
    """What a user would otherwise write: a Python loop of single fits, with
    `freeflight.fit` (compiled once: every flight has the same shape) and with SciPy
    (`least_squares(method="lm")` + `solve_ivp`, finite differences), both from the
    starting values `fit_batch` uses, on the same B3 flights."""
    import warnings

    import freeflight as ff
    import peers

    warnings.simplefilter("ignore")
    flights, _ = C.monte_carlo(max(n_fit, n_scipy), seed=seed)
    batch = ff.fit_batch("pitch-cubic", flights)
    names = batch.free
    ff.fit("pitch-cubic", flights[0])  # compiles
    began = time.perf_counter()
    fitted = [ff.fit("pitch-cubic", f).converged for f in flights[:n_fit]]
    fit_seconds = time.perf_counter() - began
    began = time.perf_counter()
    scipy = []
    for i, f in enumerate(flights[:n_scipy]):
        start = {(n if n in C.COEFFICIENTS else f"{n}[{f.name}]"): v for n, v in zip(names, batch.start[i])}
        scipy.append(peers.scipy_fit([f], start)["converged"])
    scipy_seconds = time.perf_counter() - began
    return {"fit_loop_flights": n_fit, "fit_loop_fits_per_second": n_fit / fit_seconds,
            "fit_loop_converged": int(sum(fitted)), "scipy_loop_flights": n_scipy,
            "scipy_loop_fits_per_second": n_scipy / scipy_seconds, "scipy_loop_converged": int(sum(scipy))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 100, 1000, 10000])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2],
                        help="CPU devices per process (freeflight.use_cpu_cores; default: 1 and 2)")
    parser.add_argument("--chunk", type=int, default=None, help="chunk_size per device (default: fit_batch's)")
    parser.add_argument("--quick", action="store_true", help="sizes up to 1,000")
    parser.add_argument("--name", default="b3_throughput", help="results/NAME.json")
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--loops", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processes", type=int, nargs="+", default=[1],
                        help="worker processes, each pinned to a core and fitting its share (default: 1)")
    parser.add_argument("--campaigns", nargs="+", default=list(C.CAMPAIGNS), choices=list(C.CAMPAIGNS),
                        help="flight campaigns, each N run for every one in turn (default: both)")
    parser.add_argument("--part", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--parts", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--barrier", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.chunk, args.seed, args.part, args.parts, args.barrier,
                                args.devices[0], args.campaigns[0])))
        return
    if args.loops:
        print(json.dumps(loops(seed=args.seed)))
        return
    sizes = [s for s in args.sizes if not args.quick or s <= 1000]
    rows = []
    for processes in args.processes:
        for devices in args.devices:
            for n in sizes:
                if (processes > 1 or devices > 1) and n < 1000:  # pays off for large batches only
                    continue
                for campaign in args.campaigns:  # side by side: the machine's load drifts slowly
                    row = run_processes(n, processes, devices, args.chunk, args.seed, campaign)
                    rows.append(row)
                    print(f"  N = {n:6d}, {campaign:13s}, {processes} process(es) x {row['devices']} device(s): "
                          f"{row['fits_per_second']:8.1f} fits/s, peak RSS {row['peak_rss_mb']:.0f} MB, "
                          f"{row['converged']} converged, mean steps {row['mean_steps']:.1f}", flush=True)
    for row in rows:  # heterogeneous throughput against the homogeneous of the same N and devices
        same = [r for r in rows if r["campaign"] == "homogeneous" and r["n"] == row["n"]
                and r["devices"] == row["devices"] and r["processes"] == row["processes"]]
        row["of_homogeneous"] = row["fits_per_second"] / same[0]["fits_per_second"] if same else float("nan")
    done = subprocess.run([sys.executable, __file__, "--loops", "--seed", str(args.seed)], capture_output=True,
                          text=True)
    if done.returncode:
        print(done.stderr[-3000:], file=sys.stderr)
        raise SystemExit("B3 loop baseline failed")
    baseline = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"  a loop of freeflight.fit: {baseline['fit_loop_fits_per_second']:.1f} fits/s "
          f"({baseline['fit_loop_converged']}/{baseline['fit_loop_flights']} converged); a loop of SciPy LM: "
          f"{baseline['scipy_loop_fits_per_second']:.2f} fits/s ({baseline['scipy_loop_converged']}/"
          f"{baseline['scipy_loop_flights']})", flush=True)
    steps = one_flight_steps()
    per_evaluation = flops_per_evaluation(steps)
    gflops = matmul_gflops()
    for row in rows:
        evaluations = row["mean_steps"] + 2  # solver steps + the two start candidates of the batch start
        row["floor_mflop_per_fit"] = evaluations * per_evaluation / 1e6
        row["achieved_mflops"] = row["floor_mflop_per_fit"] * row["fits_per_second"]
        # The floor in time: the integrations' flops at the machine's matmul rate.
        row["floor_fits_per_second"] = gflops * 1e3 / row["floor_mflop_per_fit"]
        row["times_floor"] = row["floor_fits_per_second"] / row["fits_per_second"]
    columns = ["n", "campaign", "processes", "devices", "chunk_size", "seconds", "fits_per_second",
               "of_homogeneous", "peak_rss_mb", "converged", "median_iterations", "max_iterations", "mean_steps",
               "floor_fits_per_second", "times_floor"]
    print(C.table(rows, columns, "B3: batch throughput (goals: >= 1,000 fits/s at N = 10,000, < 2 GB, for both "
                                 "campaigns; heterogeneous >= 0.75 of homogeneous)"))
    print(f"\nfloor: {steps} Tsit5 steps x {STAGES} stages x ({RHS_FLOPS} + 6 x {JVP_FLOPS}) flops + update "
          f"= {per_evaluation / 1e3:.0f} kflop per forward-mode evaluation")
    print(f"machine: {gflops:.1f} GFLOP/s float64 on a {1500}x{1500} NumPy matrix product")
    path = C.write(args.name, {"rows": rows, "one_flight_steps": steps, "flops_per_evaluation": per_evaluation,
                               "matmul_gflops": gflops, "loops": baseline})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
