"""B9: spark-range reductions with `six-dof` (issue #19), against SciPy.

Data: shots of the 20 mm-class shell of `freeflight.models.six_dof` (50 stations over
150 m; launch speed 900-940 m/s, angles +-3 deg, rates +-0.15 deg/m, spin following
the speed), integrated by the independent SciPy reference of the tests
(`tests/six_dof_reference.py`: time as the variable, a quaternion of the rolling body,
Euler's equations; rtol 1e-10), never by freeflight; Gaussian noise of a spark range
(1 us, 0.5 mm, 0.5 mm, 0.1 deg, 0.1 deg).

Peer: what a SciPy user writes for the same reduction: the documented equations in
x (McCoy's body axis and angular momentum, NumPy scalars), ``solve_ivp`` (DOP853,
rtol 1e-8) at the stations, ``least_squares`` (trust-region reflective, 2-point
finite differences, ``x_scale="jac"``; for several shots ``jac_sparsity``, so that
one evaluation perturbs one unknown of every shot), from freeflight's own data-based
start (the peer gets the same start, so the comparison is the corrections alone).

Rows:

- one shot and a five-shot programme (shared coefficients): freeflight ``fit``
  (compiled: median of 3 calls after one) and the peer (one call), their sds and the
  largest difference of their coefficients in standard errors;
- 1,000 shots fitted one by one with ``fit_batch`` (100 reference motions, each with
  10 noise draws), against the peer's median time per shot (5 shots) x 1,000;
- accuracy over 40 seeds of five-shot programmes: convergence, the coverage of the
  standard errors (|z| < 1 and < 2 over the 8 coefficients), the largest and RMS
  errors of CX0, Cma and Cmq against the issue's 0.5%, 1% and 10%.

Usage: ``python benchmarks/b9_range.py [--quick]`` (quick: 10 seeds, 200 shots).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import statistics
import time
import warnings

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

import _common as C
import six_dof_reference as ref

NOISE = {"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1}
CHANNELS = tuple(NOISE)
COEFFICIENTS = ("CX0", "CX2", "CNa", "Cma", "Cmq", "CYpa", "Cnpa", "Clp")
INITIAL = ("t0", "y0", "z0", "u0", "v0", "w0", "theta0", "psi0", "dtheta0", "dpsi0", "p0")
STATIONS = np.linspace(2.0, 150.0, 50)


def _truth():
    from freeflight.models import six_dof

    return dict(six_dof.TRUTH), dict(six_dof.SHELL)


def shot_values(rng):
    truth, _ = _truth()
    u0 = 920.0 + rng.uniform(-20, 20)
    return {**truth, "u0": u0, "theta0": rng.uniform(-3, 3), "psi0": rng.uniform(-3, 3),
            "dtheta0": rng.uniform(-0.15, 0.15), "dpsi0": rng.uniform(-0.15, 0.15),
            "p0": 12000.0 * u0 / 920.0 + rng.uniform(-300, 300), "v0": rng.uniform(-1, 1), "w0": rng.uniform(-1, 1),
            "t0": rng.uniform(0, 2e-3), "y0": rng.uniform(-5e-3, 5e-3), "z0": rng.uniform(-5e-3, 5e-3)}


def _exact(values):
    _, shell = _truth()
    return ref.six_dof(values, shell, STATIONS, rtol=1e-10, atol=1e-11)


def motions(count, seed):
    """`count` exact reference motions (two processes)."""
    rng = np.random.default_rng(seed)
    values = [shot_values(rng) for _ in range(count)]
    with multiprocessing.get_context("spawn").Pool(2) as pool:  # no fork of a process running JAX
        return values, pool.map(_exact, values)


def noisy(exact, rng, names):
    import freeflight as ff

    _, shell = _truth()
    flights = []
    for name, motion in zip(names, exact):
        columns = {c: motion[c] + rng.normal(0.0, NOISE[c], STATIONS.size) for c in CHANNELS}
        columns.update({k: np.full(STATIONS.size, v) for k, v in shell.items()})
        flights.append(ff.Flight(name, STATIONS, columns))
    return ff.Flights(flights)


# -- the SciPy peer ---------------------------------------------------------------------------


def _peer_rhs(coef, k):
    """The documented equations in x (McCoy's body axis and angular momentum), the
    loads from the tests' scalar force model (`six_dof_reference.loads_of`)."""
    m, ix, iy = k["mass"], k["Ix"], k["Iy"]
    loads = ref.loads_of(coef, k)
    g = ref.G

    def rhs(x, s):
        t, y, z, u, v, w, ax, ay, az, hx, hy, hz = s
        n = math.sqrt(ax * ax + ay * ay + az * az)
        ex, ey, ez = ax / n, ay / n, az / n
        h_axial = hx * ex + hy * ey + hz * ez
        spin = iy / ix * h_axial
        (Fx, Fy, Fz), (Mx, My, Mz) = loads(u, v, w, ex, ey, ez, spin, hx - h_axial * ex, hy - h_axial * ey,
                                           hz - h_axial * ez)
        return [1 / u, v / u, w / u, Fx / m / u, Fy / m / u, (Fz / m + g) / u,
                (hy * az - hz * ay) / u, (hz * ax - hx * az) / u, (hx * ay - hy * ax) / u,
                Mx / iy / u, My / iy / u, Mz / iy / u]

    return rhs


def _peer_state(ic, k):
    deg = math.pi / 180
    th, ps = ic["theta0"] * deg, ic["psi0"] * deg
    e = np.array([math.cos(th) * math.cos(ps), math.cos(th) * math.sin(ps), -math.sin(th)])
    e_t = np.array([-math.sin(th) * math.cos(ps), -math.sin(th) * math.sin(ps), -math.cos(th)])
    e_p = np.array([-math.cos(th) * math.sin(ps), math.cos(th) * math.cos(ps), 0.0])
    rate = ic["u0"] * (e_t * ic["dtheta0"] + e_p * ic["dpsi0"]) * deg
    h = k["Ix"] / k["Iy"] * ic["p0"] * e + np.cross(e, rate)
    return np.concatenate([[ic["t0"], ic["y0"], ic["z0"], ic["u0"], ic["v0"], ic["w0"]], e, h])


def _peer_shot(coef, ic, k, x):
    sol = solve_ivp(_peer_rhs(coef, k), (0.0, x[-1]), _peer_state(ic, k), method="DOP853", rtol=1e-8,
                    atol=1e-10, t_eval=x)
    if not sol.success or sol.y.shape[1] != len(x):
        return None
    t, y, z = sol.y[0], sol.y[1], sol.y[2]
    a = sol.y[6:9]
    theta = np.degrees(np.arcsin(np.clip(-a[2] / np.linalg.norm(a, axis=0), -1, 1)))
    psi = np.degrees(np.arctan2(a[1], a[0]))
    return {"t": t, "y": y, "z": z, "theta": theta, "psi": psi}


def scipy_fit(flights, start):
    """The peer's joint fit of `flights` from `start` (freeflight names)."""
    names = list(COEFFICIENTS) + [f"{n}[{f.name}]" for f in flights for n in INITIAL]
    x0 = np.array([start[n] for n in names])
    k = [{c: f.constant(c) for c in ("mass", "Ix", "Iy", "diameter", "rho")} for f in flights]
    measured = [np.concatenate([f.columns[c] / NOISE[c] for c in CHANNELS]) for f in flights]
    n_res = sum(len(m) for m in measured)
    calls = [0]

    def residuals(p):
        calls[0] += 1
        coef = dict(zip(COEFFICIENTS, p[:8]))
        out = []
        for i, f in enumerate(flights):
            ic = dict(zip(INITIAL, p[8 + 11 * i: 19 + 11 * i]))
            motion = _peer_shot(coef, ic, k[i], f.x)
            if motion is None:
                return np.full(n_res, 1e6)
            out.append(np.concatenate([motion[c] / NOISE[c] for c in CHANNELS]) - measured[i])
        return np.concatenate(out)

    sparsity = lil_matrix((n_res, len(names)), dtype=int)
    rows = 0
    for i, m in enumerate(measured):
        sparsity[rows: rows + len(m), :8] = 1
        sparsity[rows: rows + len(m), 8 + 11 * i: 19 + 11 * i] = 1
        rows += len(m)
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solution = least_squares(residuals, x0, method="trf", x_scale="jac",
                                 jac_sparsity=sparsity if len(flights) > 1 else None)
    seconds = time.perf_counter() - began
    dof = n_res - len(names)
    return {"values": dict(zip(names, solution.x)), "sd": float(np.sqrt(2 * solution.cost / dof)),
            "evaluations": calls[0], "seconds": seconds, "success": bool(solution.success)}


# -- the rows ---------------------------------------------------------------------------------


def _fit(flights):
    import freeflight as ff

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ff.fit("six-dof", flights, noise=NOISE)


def joint_row(label, flights):
    import freeflight as ff

    first = time.perf_counter()
    result = _fit(flights)
    first = time.perf_counter() - first
    _, wall, _ = C.sampled(lambda: _fit(flights), repeats=3, budget_s=30.0, min_time_s=0.0, max_repeats=3)
    model = ff.models.get("six-dof")
    start = model.start(model, flights, {})
    peer = scipy_fit(flights, start)
    apart = max(abs(peer["values"][n] - result.parameters[n].value) / result.parameters[n].stderr
                for n in COEFFICIENTS)
    ours = statistics.median(wall)
    return {"case": label, "unknowns": result.n_free, "freeflight_s": ours, "freeflight_first_call_s": first,
            "freeflight_iterations": result.iterations, "freeflight_sd": result.sd, "scipy_s": peer["seconds"],
            "scipy_evaluations": peer["evaluations"], "scipy_sd": peer["sd"], "scipy_success": peer["success"],
            "ratio": peer["seconds"] / ours, "coefficients_apart_in_stderr": apart}


def batch_row(shots, exact, rng, peer_seconds):
    import freeflight as ff

    names = [f"s{i:04d}" for i in range(shots)]
    repeats = shots // len(exact)
    flights = noisy([exact[i % len(exact)] for i in range(shots)], rng, names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        began = time.perf_counter()
        batch = ff.fit_batch("six-dof", flights, noise=NOISE)
        seconds = time.perf_counter() - began
    converged = int(np.sum(batch.converged))
    return {"case": f"{shots} shots one by one (fit_batch; {len(exact)} motions x {repeats} noise draws)",
            "freeflight_s": seconds, "shots_per_s": shots / seconds, "converged": converged,
            "scipy_s_estimated": peer_seconds * shots, "ratio": peer_seconds * shots / seconds,
            "peak_rss_mb": C.peak_rss_mb()}


def accuracy_row(seeds, truth):
    z, errors, converged = [], {n: [] for n in ("CX0", "Cma", "Cmq")}, 0
    _, everything = motions(5 * seeds, 5000)
    for seed in range(seeds):
        exact = everything[5 * seed: 5 * seed + 5]
        flights = noisy(exact, np.random.default_rng(seed), [f"r{seed}s{i}" for i in range(5)])
        result = _fit(flights)
        converged += bool(result.converged)
        for n in COEFFICIENTS:
            z.append((result.parameters[n].value - truth[n]) / result.parameters[n].stderr)
        for n in errors:
            errors[n].append(100 * (result.parameters[n].value / truth[n] - 1))
    z = np.abs(np.array(z))
    row = {"case": f"{seeds} five-shot programmes", "converged": converged, "within_1_stderr": float(np.mean(z < 1)),
           "within_2_stderr": float(np.mean(z < 2)), "expected_1_2": [0.683, 0.954]}
    for n, e in errors.items():
        row[f"{n}_max_error_pct"] = float(np.max(np.abs(e)))
        row[f"{n}_rms_error_pct"] = float(np.sqrt(np.mean(np.square(e))))
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    truth, _ = _truth()
    rng = np.random.default_rng(0)
    values, exact = motions(100, 1)
    one = noisy(exact[:1], rng, ["one"])
    five = noisy(exact[1:6], rng, [f"p{i}" for i in range(5)])
    rows = [joint_row("one shot", one), joint_row("five shots, shared coefficients", five)]
    print(C.table(rows, ["case", "unknowns", "freeflight_s", "freeflight_first_call_s", "scipy_s", "ratio",
                         "freeflight_sd", "scipy_sd", "coefficients_apart_in_stderr"], "B9 joint fits"), flush=True)
    peer_times = [scipy_fit(noisy([m], rng, ["peer"]), _start(noisy([m], rng, ["peer"])))["seconds"]
                  for m in exact[6:11]]
    shots = 200 if args.quick else 1000
    rows.append(batch_row(shots, exact, rng, statistics.median(peer_times)))
    print(C.table(rows[-1:], ["case", "freeflight_s", "shots_per_s", "converged", "scipy_s_estimated", "ratio",
                              "peak_rss_mb"], "B9 many shots"), flush=True)
    rows.append(accuracy_row(10 if args.quick else 40, truth))
    print(C.table(rows[-1:], list(rows[-1]), "B9 accuracy"), flush=True)
    path = C.write("b9_range", {"machine": C.machine(), "rows": rows, "peer_seconds_per_shot": peer_times})
    print(f"wrote {path}")


def _start(flights):
    import freeflight as ff

    model = ff.models.get("six-dof")
    return model.start(model, flights, {})


if __name__ == "__main__":
    main()
