"""B8: joint fits of many flights, by blocks against the dense solve (issue #22).

Gemini-like flights (Eq. 2; shared C1..C4, each flight's own initial conditions;
amplitudes 4-15 deg, rates +-0.3 deg/ft; 24 stations; 0.3 deg white noise; data from
the NumPy RK4 of `_common`, never from freeflight), fitted jointly by ``ff.fit``:
p = 4 + 2 F unknowns. Each (solve, size) runs in a fresh process: one call to compile,
then the median of 3 compiled calls and the process's peak resident memory. The
dense solve (`freeflight._blocks.MIN_FLIGHTS` raised out of reach) runs up to 256
flights; where both run, the largest differences of values and standard errors
(relative, and in standard errors) are recorded. One row with AR(1) noise (lag-1
correlation 0.6) shows the colored-residual statistics, which still take the dense
SVD and REML (not by blocks). `start_s` is the time of the model's data-based start
candidates alone (part of `blocks_s`): computed on rows of flights, it should grow
linearly with the flights at a small cost per flight.

Usage: ``python benchmarks/b8_joint_fits.py``
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
import warnings

import numpy as np

import _common as C

BLOCK_SIZES = (4, 16, 64, 128, 256, 512, 1024)
DENSE_SIZES = (4, 16, 64, 128, 256)
COLORED = 64


def flights(n, seed=0, noise=0.3, rho=0.0):
    import freeflight as ff

    rng = np.random.default_rng(seed)
    x = np.linspace(5.0, 200.0, 24)
    coef = np.tile([C.GEMINI[c] for c in C.COEFFICIENTS], (n, 1))
    y0 = np.stack([rng.uniform(4, 15, n) * rng.choice([-1, 1], n), rng.uniform(-0.3, 0.3, n)], axis=1)
    e = rng.normal(0, noise, (n, x.size))
    for s in range(1, x.size):  # AR(1) of stationary variance noise^2
        e[:, s] = rho * e[:, s - 1] + np.sqrt(1 - rho**2) * e[:, s]
    alpha = C.rk4_pitch_cubic(coef, y0, x) + e
    return ff.Flights([ff.Flight(f"f{i:04d}", x, {"alpha": alpha[i]}) for i in range(n)])


def one(n: int, mode: str, rho: float) -> dict:
    """Fit n flights (in this process) and return the timings and the fit."""
    import freeflight as ff
    from freeflight import _blocks

    warnings.simplefilter("ignore")
    if mode == "dense":
        _blocks.MIN_FLIGHTS = 10**9
    data = flights(n, rho=rho)
    began = time.perf_counter()
    result = ff.fit("pitch-cubic", data)
    first = time.perf_counter() - began
    times, starts = [], []
    model = ff.models.get("pitch-cubic")
    for _ in range(3):
        began = time.perf_counter()
        result = ff.fit("pitch-cubic", data)
        times.append(time.perf_counter() - began)
        began = time.perf_counter()
        model.start(model, data, {})  # the data-based start candidates alone (part of the fit's time)
        starts.append(time.perf_counter() - began)
    return {"flights": n, "solve": mode, "rho": rho, "unknowns": len(result.free), "first_s": first,
            "compiled_s": statistics.median(times), "start_s": statistics.median(starts), "iterations": result.iterations, "status": result.status,
            "peak_mb": C.peak_rss_mb(), "ar_order": result.residual_model["alpha"][0],
            "values": {k: result.parameters[k].value for k in result.free},
            "stderr": {k: result.parameters[k].stderr for k in result.free}}


def run(n: int, mode: str, rho: float = 0.0) -> dict:
    out = subprocess.run([sys.executable, __file__, "--one", str(n), mode, str(rho)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    runs = {}
    for n in BLOCK_SIZES:
        runs[("blocks", n)] = run(n, "blocks")
        if n in DENSE_SIZES:
            runs[("dense", n)] = run(n, "dense")
    colored = run(COLORED, "blocks", 0.6)
    rows = []
    for n in BLOCK_SIZES:
        b, d = runs[("blocks", n)], runs.get(("dense", n))
        row = {"flights": n, "unknowns": b["unknowns"], "blocks_s": b["compiled_s"], "blocks_mb": b["peak_mb"],
               "iterations": b["iterations"], "start_s": b["start_s"], "dense_s": d["compiled_s"] if d else None,
               "dense_mb": d["peak_mb"] if d else None, "value_rel": None, "value_in_se": None, "stderr_rel": None}
        if d:
            names = list(b["values"])
            row["value_rel"] = max(abs(b["values"][k] - d["values"][k]) / abs(d["values"][k]) for k in names)
            row["value_in_se"] = max(abs(b["values"][k] - d["values"][k]) / d["stderr"][k] for k in names)
            row["stderr_rel"] = max(abs(b["stderr"][k] - d["stderr"][k]) / d["stderr"][k] for k in names)
        rows.append(row)
    base = runs[("blocks", 64)]["compiled_s"]
    ratio = {n: runs[("blocks", n)]["compiled_s"] / base for n in BLOCK_SIZES}
    print(C.table(rows, ["flights", "unknowns", "iterations", "blocks_s", "start_s", "dense_s", "blocks_mb", "dense_mb",
                         "value_rel", "value_in_se", "stderr_rel"], "B8: joint fits (compiled call)"))
    print("time relative to 64 flights (blocks):", {n: round(r, 2) for n, r in ratio.items()})
    print(f"AR(1) 0.6 noise, {COLORED} flights: {colored['compiled_s']:.2f} s (AR order {colored['ar_order']}; "
          f"white: {runs[('blocks', COLORED)]['compiled_s']:.2f} s)")
    C.write("b8_joint_fits", {"machine": C.machine(), "rows": rows, "relative_to_64": ratio,
                              "colored": {k: v for k, v in colored.items() if k not in ("values", "stderr")}})


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--one":
        print(json.dumps(one(int(sys.argv[2]), sys.argv[3], float(sys.argv[4]))))
    else:
        main()
