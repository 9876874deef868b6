"""A simulated HFB-320-like aircraft and its maximum-likelihood output-error fit in
SciPy alone (issue #15): the reference for freeflight's per-channel noise fit.

The book's HFB-320 flight data cannot be shipped, so this module makes data of the
same shape from our own model: a linear longitudinal aircraft (short period and
phugoid) about level trim at ``VREF = 100 m/s``, time ``t`` in seconds from 0::

    u      = V - VREF                                                   (m/s)
    V'     = Xu u + Xa alpha - G theta + Xdt dt
    alpha' = Zu u + Za alpha + (1 + Zq) q + Zde de
    q'     = Mu u + Ma alpha + Mq q + Mde de
    theta' = q

measured in 7 channels in 5 units::

    V (m/s), alpha (rad), theta (rad), q (rad/s),
    qdot = q'                                 (rad/s^2)
    ax   = Xu u + Xa alpha + Xdt dt           (m/s^2, specific force along x: V' + G theta)
    az   = VREF (Zu u + Za alpha + Zq q + Zde de)   (m/s^2, along z, down: VREF (alpha' - q))

with two known inputs given at the sample times and interpolated LINEARLY between
them (``np.interp``, what a user's sampled input means): the elevator ``de`` (rad),
a 3-2-1-1 sequence, and the throttle ``dt`` (-), a step. 11 coefficients and the 4
initial states ``V0, alpha0, q0, theta0`` (at t = 0) are unknown: 15 unknowns.

Everything up to `freeflight_model` is NumPy/SciPy only:

- `simulate_truth`: ``solve_ivp`` of the vector field (DOP853, rtol 1e-10, atol
  1e-12, ``max_step`` = the sample interval), restarted at every corner of the
  interpolated inputs so that no step straddles one (`integrate`: integrated across
  the corners instead, DOP853 at rtol 1e-10 still errs by 1e-7 m/s in V; restarted,
  the truth and the sensitivity integration agree to 1e-13).
- `make_data(seed)`: 601 samples over 30 s (20 Hz) with white Gaussian noise of
  `SIGMAS` per channel.
- `mle_reference(data, start)`: the maximum-likelihood output-error solution with
  unknown per-channel noise (``least_squares`` on residuals / sigma_j, sigma_j^2
  relaxed to the mean squared residual of channel j until the sigmas change by less
  than 1e-6 relative). The Jacobian comes from the forward sensitivity equations
  integrated with the states (same tolerances), hand-derived for this linear model
  (checked against finite differences of `simulate_truth` by the tests). Standard
  errors are Cramer-Rao, ``inv(J^T W J)`` with ``W = diag(1/sigma_j^2)`` at the ML
  sigmas, NOT rescaled (a fit that reports ``s^2 (J_w^T J_w)^-1`` with ``s^2 =
  chi2_w / (n - p)`` gives them times ``sqrt(n / (n - p))``, `DOF_FACTOR`).
- `lsq_reference(data, start)`: the plain unweighted least-squares fit, for contrast.

`freeflight_model` and `freeflight_flights` give the same model and data to freeflight.
"""

from __future__ import annotations

import bisect

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

G = 9.81  # m/s^2
VREF = 100.0  # trim speed, m/s

STATES = ("V", "alpha", "q", "theta")
COEFFICIENTS = ("Xu", "Xa", "Xdt", "Zu", "Za", "Zq", "Zde", "Mu", "Ma", "Mq", "Mde")
INITIAL = tuple(f"{s}0" for s in STATES)  # freeflight's names of the initial states
PARAMETERS = COEFFICIENTS + INITIAL
CHANNELS = ("V", "alpha", "theta", "q", "qdot", "ax", "az")
INPUTS = ("de", "dt")

UNITS = {
    # coefficients
    "Xu": "1/s", "Xa": "m/s^2/rad", "Xdt": "m/s^2",
    "Zu": "rad/m", "Za": "1/s", "Zq": "-", "Zde": "1/s",
    "Mu": "rad/(m s)", "Ma": "1/s^2", "Mq": "1/s", "Mde": "1/s^2",
    # initial states
    "V0": "m/s", "alpha0": "rad", "q0": "rad/s", "theta0": "rad",
    # channels (the units freeflight reads from Model.units by channel name)
    "V": "m/s", "alpha": "rad", "theta": "rad", "q": "rad/s", "qdot": "rad/s^2",
    "ax": "m/s^2", "az": "m/s^2",
}

#: True coefficients: a business jet at 100 m/s. Short period about 2.6 rad/s with
#: damping ratio 0.5; phugoid period about 45 s.
TRUTH = {
    "Xu": -0.03, "Xa": 6.0, "Xdt": 2.0,
    "Zu": -0.002, "Za": -1.2, "Zq": -0.03, "Zde": -0.1,
    "Mu": 0.002, "Ma": -5.0, "Mq": -1.5, "Mde": -8.0,
}
#: True initial states at t = 0 (slightly off trim).
X0 = {"V0": 100.5, "alpha0": 0.005, "q0": 0.0, "theta0": 0.002}

#: Measurement noise (standard deviation) per channel, in the channel's unit.
SIGMAS = {"V": 0.2, "alpha": 0.002, "theta": 0.002, "q": 0.003, "qdot": 0.01, "ax": 0.05, "az": 0.05}

SAMPLES = 601
DURATION = 30.0  # s; 20 Hz
RTOL, ATOL = 1e-10, 1e-12


# ---------------------------------------------------------------------------- inputs


def elevator_3211(t, start=1.0, unit=0.6, amplitude=0.02):
    """A 3-2-1-1 elevator sequence (rad): +A for 3 units, -A for 2, +A for 1, -A for 1."""
    t = np.asarray(t, dtype=float)
    edges = start + unit * np.cumsum([0, 3, 2, 1, 1])
    signs = (1.0, -1.0, 1.0, -1.0)
    out = np.zeros_like(t)
    for a, b, s in zip(edges[:-1], edges[1:], signs):
        out[(t >= a) & (t < b)] = s * amplitude
    return out


def elevator(t):
    """Two 3-2-1-1 sequences, the second reversed, for the short period and the phugoid."""
    return elevator_3211(t, start=1.0) - elevator_3211(t, start=16.0, amplitude=0.015)


def throttle(t, at=8.0, step=0.1):
    """A throttle step (nondimensional) at `at` s."""
    return np.where(np.asarray(t, dtype=float) >= at, step, 0.0)


# ------------------------------------------------------------------ model (NumPy only)


def vector_field(x, coef, de, dt):
    """``[V', alpha', q', theta']`` at state `x` (ordered as `STATES`) and inputs."""
    V, alpha, q, theta = x
    u = V - VREF
    c = coef
    return np.array([
        c["Xu"] * u + c["Xa"] * alpha - G * theta + c["Xdt"] * dt,
        c["Zu"] * u + c["Za"] * alpha + (1.0 + c["Zq"]) * q + c["Zde"] * de,
        c["Mu"] * u + c["Ma"] * alpha + c["Mq"] * q + c["Mde"] * de,
        q,
    ])


def observe(x, coef, de, dt):
    """The 7 channels (ordered as `CHANNELS`) at states `x` ``(4, n)`` and inputs ``(n,)``."""
    V, alpha, q, theta = x
    u = V - VREF
    c = coef
    qdot = c["Mu"] * u + c["Ma"] * alpha + c["Mq"] * q + c["Mde"] * de
    ax = c["Xu"] * u + c["Xa"] * alpha + c["Xdt"] * dt
    az = VREF * (c["Zu"] * u + c["Za"] * alpha + c["Zq"] * q + c["Zde"] * de)
    return np.array([V, alpha, theta, q, qdot, ax, az])


def corners(t, inputs) -> np.ndarray:
    """The sample times where a linearly interpolated input changes slope."""
    t = np.asarray(t, dtype=float)
    index = set()
    for u in inputs:
        slope = np.diff(np.asarray(u, dtype=float)) / np.diff(t)
        index.update((np.flatnonzero(slope[1:] != slope[:-1]) + 1).tolist())
    return t[sorted(index)]


def integrate(rhs, t, y0, inputs) -> np.ndarray:
    """``solve_ivp`` of ``y' = rhs(s, y)`` from ``y(t[0]) = y0``, the states at `t`
    ``(len(y0), n)``: DOP853 at rtol `RTOL`, atol `ATOL`, steps no longer than a sample
    interval, restarted at every corner of the linearly interpolated `inputs` so that
    no step straddles one (the vector field is smooth within each piece)."""
    t = np.asarray(t, dtype=float)
    edges = np.concatenate([[t[0]], corners(t, inputs), [t[-1]]])
    out = np.empty((len(y0), len(t)))
    out[:, 0] = y0
    y, done = np.asarray(y0, dtype=float), 1
    max_step = float(np.min(np.diff(t)))
    for a, b in zip(edges[:-1], edges[1:]):
        if b <= a:
            continue
        stop = int(np.searchsorted(t, b, side="right"))
        solution = solve_ivp(rhs, (a, b), y, method="DOP853", t_eval=t[done:stop], rtol=RTOL, atol=ATOL,
                             max_step=max_step)
        if not solution.success:
            raise RuntimeError(f"integration failed at t = {a:g}..{b:g}: {solution.message}")
        out[:, done:stop] = solution.y
        y, done = solution.y[:, -1], stop
    return out


def simulate_truth(params, t, de, dt, x0):
    """The 7 noise-free channels at the times `t`, ``{channel: (n,)}``.

    `params`: the coefficients by name; `de`, `dt`: the inputs at `t`, interpolated
    linearly between samples; `x0`: the initial states ``{V0, alpha0, q0, theta0}``
    at ``t[0]``. `integrate`: DOP853 at rtol 1e-10, atol 1e-12, steps no longer than
    a sample interval, restarted at the input corners.
    """
    t, de, dt = (np.asarray(a, dtype=float) for a in (t, de, dt))
    y0 = [float(x0[n]) for n in INITIAL]

    def rhs(s, y):
        return vector_field(y, params, np.interp(s, t, de), np.interp(s, t, dt))

    return dict(zip(CHANNELS, observe(integrate(rhs, t, y0, (de, dt)), params, de, dt)))


def make_data(seed: int = 0, samples: int = SAMPLES, duration: float = DURATION) -> dict:
    """Simulated measurements: ``{"t", the 7 channels, "de", "dt"}`` as NumPy arrays,
    plus ``"truth"`` (coefficients and initial states by name), ``"sigmas"`` and
    ``"seed"``. White Gaussian noise of `SIGMAS` on every channel; the inputs are exact."""
    t = np.linspace(0.0, duration, samples)
    de, dt = elevator(t), throttle(t)
    clean = simulate_truth(TRUTH, t, de, dt, X0)
    rng = np.random.default_rng(seed)
    data = {"t": t}
    for channel in CHANNELS:
        data[channel] = clean[channel] + SIGMAS[channel] * rng.standard_normal(samples)
    data.update(de=de, dt=dt, truth={**TRUTH, **X0}, sigmas=dict(SIGMAS), seed=seed)
    return data


# -------------------------------------------------- sensitivities (forward equations)


def _matrices(c):
    """``A`` (4, 4) and ``B`` (4, 2) of ``f = A (x - [VREF, 0, 0, 0]) + B [de, dt]``."""
    A = np.array([
        [c["Xu"], c["Xa"], 0.0, -G],
        [c["Zu"], c["Za"], 1.0 + c["Zq"], 0.0],
        [c["Mu"], c["Ma"], c["Mq"], 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ])
    B = np.array([[0.0, c["Xdt"]], [c["Zde"], 0.0], [c["Mde"], 0.0], [0.0, 0.0]])
    return A, B


_XREF = np.array([VREF, 0.0, 0.0, 0.0])
_K = len(COEFFICIENTS)
_P = len(PARAMETERS)
_COL = {n: i for i, n in enumerate(COEFFICIENTS)}
#: Where each coefficient enters the vector field: row (state) and column 1 + k of
#: the (4, 1 + P) block [x | S] (in the order of `_f_coef`'s table and `COEFFICIENTS`).
_ROWS = np.array([0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2])
_COLS = 1 + np.arange(_K)


def _f_coef(x, de, dt):
    """``df/dcoef`` (4, 11) at state `x` (one point) or ``(4, n)`` (then (n, 4, 11))."""
    x = np.asarray(x, dtype=float)
    u, alpha, q = x[0] - VREF, x[1], x[2]
    out = np.zeros(np.shape(u) + (4, _K))
    for row, name, value in ((0, "Xu", u), (0, "Xa", alpha), (0, "Xdt", dt),
                             (1, "Zu", u), (1, "Za", alpha), (1, "Zq", q), (1, "Zde", de),
                             (2, "Mu", u), (2, "Ma", alpha), (2, "Mq", q), (2, "Mde", de)):
        out[..., row, _COL[name]] = value
    return out


def _linear(t, *columns):
    """``f(s) -> (column values at s)``: `np.interp` of each column (clamped at the
    ends), faster for the scalar calls of an integrator."""
    knots = t.tolist()
    values = [np.asarray(c, dtype=float).tolist() for c in columns]
    last = len(knots) - 2

    def f(s):
        i = min(max(bisect.bisect_right(knots, s) - 1, 0), last)
        w = min(max((s - knots[i]) / (knots[i + 1] - knots[i]), 0.0), 1.0)
        return tuple(v[i] + w * (v[i + 1] - v[i]) for v in values)

    return f


def simulate_with_sensitivities(params, t, de, dt) -> tuple[np.ndarray, np.ndarray]:
    """Channels ``(n, 7)`` and their derivatives with respect to `PARAMETERS` ``(n, 7, 15)``.

    `params`: every unknown by name (coefficients and initial states). The states and
    the sensitivities ``S = dx/dp`` (``S' = A S + df/dp``, ``S(0) = [0 | I]``) are
    integrated together by DOP853 at the truth's tolerances.
    """
    t, de, dt = (np.asarray(a, dtype=float) for a in (t, de, dt))
    A, B = _matrices(params)
    x0 = np.array([float(params[n]) for n in INITIAL])
    S0 = np.hstack([np.zeros((4, _K)), np.eye(4)])
    offset = -A @ _XREF
    b_de, b_dt = B[:, 0].copy(), B[:, 1].copy()

    interp = _linear(t, de, dt)

    def rhs(s, y):  # written for speed: most of a reference fit's time is spent here
        X = y.reshape(4, 1 + _P)
        d, th = interp(s)
        out = A @ X
        out[:, 0] += offset + b_de * d + b_dt * th
        u, alpha, q = X[0, 0] - VREF, X[1, 0], X[2, 0]
        out[_ROWS, _COLS] += (u, alpha, th, u, alpha, q, d, u, alpha, q, d)
        return out.ravel()

    y0 = np.hstack([x0[:, None], S0]).ravel()
    Y = integrate(rhs, t, y0, (de, dt)).reshape(4, 1 + _P, len(t))
    x, S = Y[:, 0, :], np.moveaxis(Y[:, 1:, :], -1, 0)  # (4, n), (n, 4, P)
    y = observe(x, params, de, dt).T  # (n, 7)

    # Channels: y = Hx x + (direct dependence on the coefficients), so dy/dp = Hx S + Hc.
    c = params
    Hx = np.zeros((7, 4))
    Hx[0, 0] = Hx[1, 1] = Hx[2, 3] = Hx[3, 2] = 1.0
    Hx[4] = A[2]
    Hx[5] = (c["Xu"], c["Xa"], 0.0, 0.0)
    Hx[6] = VREF * np.array((c["Zu"], c["Za"], c["Zq"], 0.0))
    fc = _f_coef(x, de, dt)  # (n, 4, K)
    Hc = np.zeros((len(t), 7, _P))
    Hc[:, 4, :_K] = fc[:, 2]  # qdot: the q' row
    Hc[:, 5, :_K] = fc[:, 0]  # ax: the V' row without the gravity term (no coefficient)
    Hc[:, 6, :_K] = VREF * fc[:, 1]  # az: VREF times the alpha' row (Zq: q, the 1 has none)
    return y, np.einsum("ck,nkp->ncp", Hx, S) + Hc


# ------------------------------------------------------------------ the reference fits


def _vector(values: dict) -> np.ndarray:
    return np.array([float(values[n]) for n in PARAMETERS])


def _named(vector) -> dict:
    return dict(zip(PARAMETERS, map(float, vector)))


class _Problem:
    """Residuals ``measured - model`` ``(n, 7)`` and their Jacobian, one integration
    per parameter vector (least_squares asks for both at the same point)."""

    def __init__(self, data):
        self.t, self.de, self.dt = data["t"], data["de"], data["dt"]
        self.measured = np.stack([np.asarray(data[c], dtype=float) for c in CHANNELS], axis=1)
        self._at, self._cache = None, None
        self.integrations = 0

    def evaluate(self, p):
        if self._at is None or not np.array_equal(p, self._at):
            y, dy = simulate_with_sensitivities(_named(p), self.t, self.de, self.dt)
            self._at, self._cache = np.array(p), (self.measured - y, -dy)
            self.integrations += 1
        return self._cache

    def fit(self, start, weights):
        """Weighted least squares (weights 1/sigma_j per channel) from `start`."""
        def fun(p):
            return (self.evaluate(p)[0] * weights).ravel()

        def jac(p):
            return (self.evaluate(p)[1] * weights[None, :, None]).reshape(-1, _P)

        return least_squares(fun, start, jac=jac, method="lm", x_scale="jac",
                             ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=200)


#: ``n / (n - p)`` for 601 x 7 samples and 15 unknowns: a fit that rescales its
#: covariance by ``chi2_w / (n - p)`` reports `mle_reference`'s standard errors times
#: ``sqrt(DOF_FACTOR)``.
DOF_FACTOR = SAMPLES * len(CHANNELS) / (SAMPLES * len(CHANNELS) - _P)


def mle_reference(data: dict, start: dict, *, tolerance: float = 1e-6, max_relaxations: int = 50) -> dict:
    """The maximum-likelihood output-error solution with unknown per-channel noise.

    Starting from `start` (every name of `PARAMETERS`) with sigma_j the RMS residual of
    channel j there, repeats: least squares of the residuals divided by sigma_j, then
    sigma_j^2 = mean squared residual of channel j, until no sigma changes by more than
    `tolerance` relative.

    **Returns:** ``{"values": {name: value}, "stderr": {name: Cramer-Rao standard
    error, inv(J^T W J) at the ML sigmas, not rescaled}, "covariance": (15, 15),
    "sigmas": {channel: sigma}, "relaxations", "integrations", "n", "p"}``.
    """
    problem = _Problem(data)
    p = _vector(start)
    sigmas = np.sqrt(np.mean(problem.evaluate(p)[0] ** 2, axis=0))
    for relaxation in range(1, max_relaxations + 1):
        solution = problem.fit(p, 1.0 / sigmas)
        if not solution.success:
            raise RuntimeError(f"MLE reference: least squares failed: {solution.message}")
        p = solution.x
        new = np.sqrt(np.mean(problem.evaluate(p)[0] ** 2, axis=0))
        change = np.max(np.abs(new / sigmas - 1.0))
        sigmas = new
        if change < tolerance:
            break
    else:
        raise RuntimeError(f"MLE reference: sigmas did not settle in {max_relaxations} relaxations")
    # The last fit's weights differ from the final sigmas by less than `tolerance`
    # relative, which moves the values by about as many standard errors: no refit.
    residuals, J = problem.evaluate(p)
    Jw = (J / sigmas[None, :, None]).reshape(-1, _P)
    covariance = np.linalg.inv(Jw.T @ Jw)
    return {
        "values": _named(p),
        "stderr": _named(np.sqrt(np.diag(covariance))),
        "covariance": covariance,
        "sigmas": dict(zip(CHANNELS, map(float, sigmas))),
        "relaxations": relaxation,
        "integrations": problem.integrations,
        "n": residuals.size,
        "p": _P,
    }


def lsq_reference(data: dict, start: dict) -> dict:
    """The unweighted least-squares fit (every channel weight 1, in its own unit).

    **Returns:** ``{"values", "stderr": the pooled s^2 (J^T J)^-1 a naive fit reports,
    "stderr_sandwich": the true spread with the per-channel noise
    (J^T J)^-1 J^T Sigma J (J^T J)^-1 at the residual sigmas, "sigmas"}``."""
    problem = _Problem(data)
    solution = problem.fit(_vector(start), np.ones(len(CHANNELS)))
    if not solution.success:
        raise RuntimeError(f"unweighted reference: least squares failed: {solution.message}")
    residuals, J = problem.evaluate(solution.x)
    n = residuals.size
    sigmas = np.sqrt(np.mean(residuals**2, axis=0))
    Jf = J.reshape(-1, _P)
    bread = np.linalg.inv(Jf.T @ Jf)
    pooled = np.sum(residuals**2) / (n - _P) * bread
    Jw = (J * sigmas[None, :, None]).reshape(-1, _P)
    sandwich = bread @ (Jw.T @ Jw) @ bread
    return {
        "values": _named(solution.x),
        "stderr": _named(np.sqrt(np.diag(pooled))),
        "stderr_sandwich": _named(np.sqrt(np.diag(sandwich))),
        "sigmas": dict(zip(CHANNELS, map(float, sigmas))),
        "integrations": problem.integrations,
    }


def perturbed_start(data: dict, factor: float = 1.2) -> dict:
    """A user's start: the coefficients `factor` times the truth (20% off by default)
    and the initial states read from the first samples."""
    start = {n: factor * TRUTH[n] for n in COEFFICIENTS}
    start.update(V0=float(data["V"][0]), alpha0=float(data["alpha"][0]), q0=float(data["q"][0]),
                 theta0=float(data["theta"][0]))
    return start


# ------------------------------------------------------------ the same for freeflight


def freeflight_model():
    """The model as a freeflight `Model` (independent variable x = time, s)."""
    import freeflight as ff

    # Arithmetic only, so the same expressions work on JAX tracers (no np.* needed).
    def field(x, state, coef, inputs):
        u = state["V"] - VREF
        alpha, q, theta = state["alpha"], state["q"], state["theta"]
        de, dt = inputs["de"], inputs["dt"]
        return {
            "V": coef["Xu"] * u + coef["Xa"] * alpha - G * theta + coef["Xdt"] * dt,
            "alpha": coef["Zu"] * u + coef["Za"] * alpha + (1.0 + coef["Zq"]) * q + coef["Zde"] * de,
            "q": coef["Mu"] * u + coef["Ma"] * alpha + coef["Mq"] * q + coef["Mde"] * de,
            "theta": q,
        }

    def channels(x, state, coef, inputs):
        rates = field(x, state, coef, inputs)
        return {
            "V": state["V"],
            "alpha": state["alpha"],
            "theta": state["theta"],
            "q": state["q"],
            "qdot": rates["q"],
            "ax": rates["V"] + G * state["theta"],  # specific force: V' without gravity
            "az": VREF * (rates["alpha"] - state["q"]),
        }

    return ff.Model(
        name="hfb-like-longitudinal",
        states=STATES,
        coefficients=COEFFICIENTS,
        vector_field=field,
        channels=CHANNELS,
        observe=channels,
        profiles=INPUTS,
        units=UNITS,
        description="Linear longitudinal aircraft (short period and phugoid) about level trim at 100 m/s; "
                    "time in s; 7 channels in 5 units; elevator and throttle inputs.",
    )


FLIGHT = "hfb"


def freeflight_flights(data: dict):
    """The data as freeflight `Flights`: one flight, x = t, the channels and the inputs."""
    import freeflight as ff

    columns = {name: data[name] for name in CHANNELS + INPUTS}
    return ff.Flights([ff.Flight(FLIGHT, data["t"], columns)])
