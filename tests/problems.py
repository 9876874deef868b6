"""Shared test problems: the paper's cases as data generators (exact trajectories from
the independent SciPy reference in `reference_equations`)."""

from __future__ import annotations

import numpy as np

import freeflight as ff
import reference_equations as ref

# Case 2 (Gemini, four flights): the paper's fitted coefficients as the truth.
GEMINI = {"C1": -0.00607, "C2": 0.000105, "C3": 0.0208, "C4": -0.0000375}
GEMINI_FLIGHTS = {  # name: (alpha0 deg, dalpha0 deg/ft): different amplitudes per flight
    "run575": (15.0, 0.30),
    "run582": (6.0, -0.20),
    "run584": (12.0, 0.50),
    "run585": (20.0, -0.40),
}
GEMINI_NOISE = 0.74

# Case 1 (linear tricyclic, exact trajectory).
TRICYCLIC = {"p": 0.05, "A1": 0.004, "A2": 0.01, "A3": 0.002, "A4": -0.001}
TRICYCLIC_IC = {"alpha0": 5.0, "dalpha0": 0.1, "beta0": -3.0, "dbeta0": 0.2}
TRICYCLIC_IX_IY = 0.6
#: Relative accuracy to which noise-free data give back their truth with the default
#: integration tolerance (rtol = atol = 1e-6; measured on the tricyclic cases: 5e-6).
#: The fit minimises the discretised sum of squares, so this is the integration's
#: error, not the method's: at rtol 1e-8 the same fits recover 5e-8.
RECOVERY = 2e-5


def gemini_flights(seed=0, noise=GEMINI_NOISE, stations=24, length=200.0, truth=GEMINI, first=5.0,
                   overrides=None, return_noise=False):
    """Four Gemini-like flights from Eq. 2 (exact, SciPy DOP853 1e-12) plus Gaussian noise.

    `overrides` maps a flight name to coefficient changes (a hidden effect). With
    `return_noise`, also the RMS of the noise actually added."""
    rng = np.random.default_rng(seed)
    x = np.linspace(first, length, stations)
    flights, added = [], []
    for name, (a0, da0) in GEMINI_FLIGHTS.items():
        coef = {**truth, **(overrides or {}).get(name, {})}
        alpha = ref.trajectory_pitch_cubic(coef, {"alpha0": a0, "dalpha0": da0}, x)
        added.append(rng.normal(0.0, noise, x.size))
        flights.append(ff.Flight(name, x, {"alpha": alpha + added[-1]}))
    flights = ff.Flights(flights)
    if return_noise:
        return flights, float(np.sqrt(np.mean(np.concatenate(added) ** 2)))
    return flights


def ar1_series(rng, size, rho):
    """One AR(1) series of unit variance and lag-1 correlation `rho` (colored noise
    along the stations), drawn one value at a time from `rng`."""
    out = np.empty(size)
    out[0] = rng.standard_normal()
    for i in range(1, size):
        out[i] = rho * out[i - 1] + np.sqrt(1 - rho**2) * rng.standard_normal()
    return out


def tricyclic_flight(stations=30, length=200.0, name="case1"):
    x = np.linspace(0.0, length, stations)
    alpha, beta = ref.trajectory_tricyclic(TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY, x)
    return ff.Flight(name, x, {"alpha": alpha, "beta": beta, "Ix_Iy": np.full(x.size, TRICYCLIC_IX_IY)})


def offset_guess(truth: dict, fraction: float, flight: str | None = None, seed: int = 0) -> dict:
    """Every value moved by at least `fraction` of itself, alternating signs."""
    rng = np.random.default_rng(seed)
    guess = {}
    for i, (name, value) in enumerate(truth.items()):
        factor = 1 + (1 if i % 2 == 0 else -1) * fraction * (1 + 0.5 * rng.random())
        key = f"{name}[{flight}]" if flight and name.endswith("0") else name
        guess[key] = value * factor
    return guess
