"""Shared pieces of the benchmarks: the machine record, test data, timing, output.

Data come from the independent SciPy reference of the tests
(`tests/reference_equations.py`, DOP853 at 1e-12) or, for the large batches of B3,
from a fine fixed-step RK4 in NumPy: never from freeflight itself.
"""

from __future__ import annotations

import json
import os
import pathlib
import platform
import resource
import statistics
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE.parent / "tests"))  # the SciPy reference and the paper's cases

import problems  # noqa: E402
import reference_equations as ref  # noqa: E402

GEMINI = problems.GEMINI
COEFFICIENTS = ("C1", "C2", "C3", "C4")
#: The one flight of B1: run575's initial conditions, 24 stations from x = 0 (so
#: that tools which take the initial state at the first sample can be compared).
B1_IC = {"alpha0": 15.0, "dalpha0": 0.30}
B1_STATIONS = np.linspace(0.0, 200.0, 24)
B1_NOISE = 0.1


def machine() -> dict:
    """Where a benchmark ran: platform, CPU model and cores, jax and its device, load."""
    import jax

    model = ""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": model or platform.processor(),
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "device_count": len(jax.devices()),
        "load_average_1_5_15": [round(v, 2) for v in load],
    }


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB): sees XLA's buffers too."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def sampled(function, repeats: int = 3, budget_s: float = 20.0, min_time_s: float = 1.0, max_repeats: int = 200):
    """``(result, wall s, CPU s)`` of at least `repeats` calls (lists), more (up to
    `max_repeats`) until `min_time_s` seconds are spent, so that a fit of a few
    milliseconds is sampled ~100 times on this noisy shared machine; fewer than
    `repeats` once `budget_s` seconds are spent (a 40 s SciPy fit is timed once)."""
    walls, cpus, result = [], [], None
    while len(walls) < max_repeats:
        wall, cpu = time.perf_counter(), time.process_time()
        result = function()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
        spent = sum(walls)
        if spent > budget_s or (len(walls) >= repeats and spent >= min_time_s):
            break
    return result, walls, cpus


def timed(function, repeats: int = 3, **options):
    """``(result, median wall s, median CPU s)`` of `sampled` calls."""
    result, walls, cpus = sampled(function, repeats, **options)
    return result, statistics.median(walls), statistics.median(cpus)


def b1_flight(seed: int = 1):
    """The B1 flight: Eq. 2 at the Gemini truth, run575's start, noise `B1_NOISE`."""
    import freeflight as ff

    rng = np.random.default_rng(seed)
    alpha = ref.trajectory_pitch_cubic(GEMINI, B1_IC, B1_STATIONS) + rng.normal(0.0, B1_NOISE, B1_STATIONS.size)
    return ff.Flight("b1", B1_STATIONS, {"alpha": alpha})


def offset(values: dict, fraction: float) -> dict:
    """Every value moved by `fraction` of itself, alternating signs (a fixed start)."""
    return {k: v * (1 + (fraction if i % 2 == 0 else -fraction)) for i, (k, v) in enumerate(values.items())}


def rk4_pitch_cubic(coef: np.ndarray, y0: np.ndarray, stations: np.ndarray, step: float = 0.05) -> np.ndarray:
    """Eq. 2 for many flights at once (NumPy RK4, `step` ft: error ~1e-10 deg here).

    `coef` (N, 4), `y0` (N, 2); returns alpha (N, S) at `stations` (multiples of
    `step` from 0 are hit exactly; others are reached by a last partial step).
    """
    c1, c2, c3, c4 = coef.T

    def f(y):
        a, da = y
        return np.stack([da, -(c1 + c2 * a * a) * da - (c3 + c4 * a * a) * a])

    y, x, out = y0.T.copy(), 0.0, []
    for target in stations:
        while x < target - 1e-12:
            h = min(step, target - x)
            k1 = f(y)
            k2 = f(y + h / 2 * k1)
            k3 = f(y + h / 2 * k2)
            k4 = f(y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            x += h
        out.append(y[0].copy())
    return np.stack(out, axis=1)


#: The two campaigns of B3. Homogeneous: amplitudes 3-15 deg, rates +-0.3 deg/ft, 0.1
#: deg noise (a median 9 iterations, few stragglers). Heterogeneous, as range data
#: come: amplitudes 4-18 deg, the same rates, 0.3 deg noise (more iterations, a tail
#: of slow flights and some that need the single fit's start).
CAMPAIGNS = {
    "homogeneous": dict(amplitudes=(3.0, 15.0), rates=0.3, noise=0.1),
    "heterogeneous": dict(amplitudes=(4.0, 18.0), rates=0.3, noise=0.3),
}


def monte_carlo(n: int, seed: int = 0, noise: float | None = None, stations=None, campaign: str = "homogeneous"):
    """`n` Eq. 2 flights of a `CAMPAIGNS` entry: coefficients 10% around the Gemini
    truth, amplitudes and initial rates uniform in the campaign's ranges, Gaussian
    noise (`noise` overrides the campaign's). Flights whose RK4 data overflow (a start
    beyond the angle where C3 + C4 alpha^2 turns negative) are dropped and replaced."""
    import freeflight as ff

    spec = CAMPAIGNS[campaign]
    noise = spec["noise"] if noise is None else noise
    stations = np.linspace(5.0, 200.0, 24) if stations is None else stations
    rng = np.random.default_rng(seed)
    low, high = spec["amplitudes"]
    flights, truths, drawn = [], [], 0
    while len(flights) < n:
        m = n - len(flights)
        coef = np.array([GEMINI[c] for c in COEFFICIENTS]) * (1 + 0.1 * rng.standard_normal((m, 4)))
        y0 = np.stack([rng.uniform(low, high, m) * rng.choice([-1, 1], m),
                       rng.uniform(-spec["rates"], spec["rates"], m)], axis=1)
        with np.errstate(all="ignore"):
            alpha = rk4_pitch_cubic(coef, y0, stations) + rng.normal(0.0, noise, (m, stations.size))
        for i in np.flatnonzero(np.all(np.isfinite(alpha) & (np.abs(alpha) < 90), axis=1)):
            flights.append(ff.Flight(f"mc{drawn + i:06d}", stations, {"alpha": alpha[i]}))
            truths.append(np.concatenate([coef[i], y0[i]]))
        drawn += m
    return flights[:n], np.array(truths[:n])


def write(name: str, payload: dict) -> pathlib.Path:
    """Write `payload` (plus the machine record) to results/NAME.json."""
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = {"benchmark": name, "machine": machine(), **payload}
    path.write_text(json.dumps(payload, indent=2, default=_plain) + "\n")
    return path


def _plain(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)


def table(rows: list[dict], columns: list[str], title: str = "") -> str:
    """A Markdown table of `rows` (dicts) over `columns`."""
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = [f"### {title}", ""] if title else []
    lines.append("| " + " | ".join(columns) + " |")
    lines.append("|" + "---|" * len(columns))
    for row in rows:
        lines.append("| " + " | ".join(cell(row.get(c, "")) for c in columns) + " |")
    return "\n".join(lines)
