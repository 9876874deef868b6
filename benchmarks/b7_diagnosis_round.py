"""B7: the time of one diagnosis round against the number of candidates (issue #16).

Gemini-like flights (Eq. 2, shared C1..C4, each flight's own initial conditions;
amplitudes 4-15 deg, rates +-0.3 deg/ft; 24 stations; 0.5 deg white noise; data from
the NumPy RK4 of `_common`, never from freeflight), correctly specified, so that the
search stops after its first round. A round is ``diagnose(..., max_rounds=1)`` less
the base ``fit`` of the same flights: every candidate refitted as a member of one
batched call, its tests, and the base fit's residual checks. Compiled calls (each size
run once first), medians of 3, the sizes alternating in one run.

Usage: ``python benchmarks/b7_diagnosis_round.py``
"""

from __future__ import annotations

import statistics
import time
import warnings

import numpy as np

import _common as C
import freeflight as ff


def flights(n, seed=0, noise=0.5):
    rng = np.random.default_rng(seed)
    x = np.linspace(5.0, 200.0, 24)
    coef = np.tile([C.GEMINI[c] for c in C.COEFFICIENTS], (n, 1))
    y0 = np.stack([rng.uniform(4, 15, n) * rng.choice([-1, 1], n), rng.uniform(-0.3, 0.3, n)], axis=1)
    alpha = C.rk4_pitch_cubic(coef, y0, x) + rng.normal(0, noise, (n, x.size))
    return ff.Flights([ff.Flight(f"f{i:03d}", x, {"alpha": alpha[i]}) for i in range(n)])


def main():
    warnings.simplefilter("ignore")
    sizes = (2, 4, 8, 16)
    data = {n: flights(n) for n in sizes}
    for n in sizes:  # compile every size first
        ff.diagnose("pitch-cubic", data[n], max_rounds=1)
    times = {n: {"diagnose": [], "fit": []} for n in sizes}
    candidates = {}
    for _ in range(3):
        for n in sizes:
            began = time.perf_counter()
            d = ff.diagnose("pitch-cubic", data[n], max_rounds=1)
            times[n]["diagnose"].append(time.perf_counter() - began)
            began = time.perf_counter()
            ff.fit("pitch-cubic", data[n])
            times[n]["fit"].append(time.perf_counter() - began)
            candidates[n] = len(d.candidates[0])
    rows = []
    for n in sizes:
        whole, base = statistics.median(times[n]["diagnose"]), statistics.median(times[n]["fit"])
        rows.append({"flights": n, "candidates": candidates[n], "diagnose_s": whole, "base_fit_s": base,
                     "round_s": whole - base, "ms_per_candidate": 1000 * (whole - base) / candidates[n]})
    print(C.table(rows, ["flights", "candidates", "diagnose_s", "base_fit_s", "round_s", "ms_per_candidate"],
                  "B7: one diagnosis round"))
    C.write("b7_diagnosis_round", {"machine": C.machine(), "rows": rows})


if __name__ == "__main__":
    main()
