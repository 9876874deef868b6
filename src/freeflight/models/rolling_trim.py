"""``rolling-trim``: large-amplitude motion of a rolling body with a c.g.-offset trim.

Chapman & Kirk (1970), case 4 ("Large Amplitudes"): an Apollo capsule ballasted off
its axis trims near 30 deg, rolls, and moves to 40 deg and more of resultant angle of
attack; the Euler angles theta, psi are measured, the roll angle phi is not. The
equations hold at any angle of attack; only the Euler angles fail, at theta = +-90 deg.

Kinematics. The flight path is the inertial X axis (Y right, Z down), flown at constant
speed, so d/dt = V d/dx and every rate is per unit distance. Body axes: x along the
axis of symmetry (nose), y, z completing a right-handed set. Attitude by the Euler
sequence yaw psi about Z, pitch theta about the new y, roll phi about the body x
(body to inertial R = Rz(psi) Ry(theta) Rx(phi)); theta > 0 is nose up, psi > 0 nose
right. The unit velocity in body axes is u = R^T X, and cos(alpha_t) = u_x =
cos(theta) cos(psi) gives the total angle of attack alpha_t. Primes are d/dx::

    phi'   = p + (q sin phi + r cos phi) tan theta          (angles in deg: times 180/pi)
    theta' = q cos phi - r sin phi
    psi'   = (q sin phi + r cos phi) / cos theta

Dynamics (axisymmetric inertia Ix, Iy = Iz; moments per Iy V^2, rates in rad/L)::

    p  = p0 + p1 x                                   body roll rate, prescribed
    k  = K + K3 sin^2(alpha_t)                       static moment, sin form
    T  = (K + K3 sin^2(trim)) sin(trim)              trim moment about body y
    q' = -k u_z + T - D q - (Ix/Iy - 1) p r
    r' =  k u_y     - D r + (Ix/Iy - 1) p q

(-k u_z, k u_y) is k (x_b cross u): a restoring moment of size k sin(alpha_t) that turns
the nose toward the velocity. T is fixed in the body (the c.g. offset lies in the body
x-z plane), so it rolls with the body; with no rates the static moment vanishes in that
plane at alpha = trim. The trim's azimuth in the body is absorbed by phi0.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._model import Example, Model, scaled_coefficients
from .._start import check_finite, continued

_DEG = 180.0 / np.pi


def rolling_trim(x, state, coef, inputs):
    """The state (theta, psi, phi in deg; q, r in rad/L) and its derivative in x."""
    theta, psi, phi = (state[k] / _DEG for k in ("theta", "psi", "phi"))
    q, r = state["q"], state["r"]
    st, ct, sp, cp, sf, cf = (f(a) for a in (theta, psi, phi) for f in (jnp.sin, jnp.cos))
    u_y = cp * st * sf - sp * cf  # velocity direction in body axes, u = R^T X
    u_z = cp * st * cf + sp * sf
    p = coef["p0"] + coef["p1"] * x
    static = coef["K"] + coef["K3"] * (u_y**2 + u_z**2)
    s_trim = jnp.sin(coef["trim"] / _DEG)
    trim_moment = (coef["K"] + coef["K3"] * s_trim**2) * s_trim
    gyro = (inputs["Ix_Iy"] - 1.0) * p
    lateral = q * sf + r * cf
    return {
        "theta": _DEG * (q * cf - r * sf),
        "psi": _DEG * lateral / ct,
        "phi": _DEG * (p + lateral * st / ct),
        "q": -static * u_z + trim_moment - coef["D"] * q - gyro * r,
        "r": static * u_y - coef["D"] * r + gyro * q,
    }


def rolling_trim_start(model, flights, fixed):
    """A rough start from linear theory: the tricyclic fit with the best (p0, K).

    Small angles, no damping: nu = psi - i theta (rad) obeys
    nu'' - i (Ix/Iy) p nu' + K nu = -i T exp(i phi), a sum of two free modes of rates
    lambda = (P +- sqrt(P^2 + 4 K)) / 2, P = (Ix/Iy) p, and the rolling trim at rate p.
    A grid over (p, K) with complex linear least squares for the three amplitudes picks
    p0, K; the trim amplitude gives trim and phi0, the fit at x = 0 the initial state.
    """
    fixed = dict(fixed or {})
    data = []
    for flight in flights:
        nu = (flight.channel("psi") - 1j * flight.channel("theta")) / _DEG
        keep = np.isfinite(nu)
        try:
            ratio = float(np.nanmean(flight.channel("Ix_Iy")))
        except Exception:  # the constant may live elsewhere; linear theory barely needs it
            ratio = 1.0
        data.append((flight.name, flight.x[keep], nu[keep], ratio if np.isfinite(ratio) else 1.0))
    span = max(x[-1] - x[0] for _, x, _, _ in data)
    step = min(np.min(np.diff(x)) for _, x, _, _ in data)
    top = 0.8 * np.pi / step  # below the Nyquist rate of the stations
    rates = [fixed["p0"]] if "p0" in fixed else np.linspace(-top, top, 241)
    omegas = [np.sqrt(fixed["K"])] if "K" in fixed else np.geomspace(0.5 * np.pi / span, top, 120)

    def solve(p, omega):
        total, fits = 0.0, []
        for name, x, nu, ratio in data:
            gyro = ratio * p
            root = np.sqrt(gyro**2 + 4 * omega**2)
            basis = np.exp(1j * np.outer(x, [(gyro + root) / 2, (gyro - root) / 2, p]))
            check_finite(basis)  # absurd stations (1e-300 apart) make the rates overflow
            amplitudes, *_ = np.linalg.lstsq(basis, nu, rcond=None)
            total += np.sum(np.abs(basis @ amplitudes - nu) ** 2)
            fits.append((name, ratio, np.array([(gyro + root) / 2, (gyro - root) / 2, p]), amplitudes))
        return total, fits

    _, p0, omega = min((solve(p, w)[0], p, w) for p in rates for w in omegas)
    fits = solve(p0, omega)[1]
    K = omega**2
    start = {"p0": float(p0), "p1": float(fixed.get("p1", 0.0)), "K": float(K), "K3": 0.0, "D": 0.0}
    trims, initial = [], {}
    for name, ratio, lam, amplitudes in fits:
        forced = amplitudes[2]
        trims.append(np.abs(forced) * (K + (ratio - 1.0) * p0**2) / K)  # T/K, T = K sin(trim)
        phi0 = np.angle(1j * forced)
        nu0, dnu0 = np.sum(amplitudes), np.sum(1j * lam * amplitudes)
        body_rate = 1j * dnu0 * np.exp(-1j * phi0)  # q + i r
        initial.update({
            f"theta0[{name}]": float(-_DEG * np.arcsin(np.clip(nu0.imag, -1, 1))),
            f"psi0[{name}]": float(_DEG * nu0.real),
            f"phi0[{name}]": float(_DEG * phi0),
            f"q0[{name}]": float(body_rate.real),
            f"r0[{name}]": float(body_rate.imag),
        })
    start["trim"] = float(_DEG * np.arcsin(np.clip(np.mean(trims), 0.0, 0.99)))
    start.update(initial)
    linear = {k: v for k, v in start.items() if k not in fixed}
    # Linear theory reads p0, K and the trim well, but at case 4's angles (trim 28 deg,
    # resultant angle to ~48 deg) a fit of the whole path from it converges to a wrong
    # minimum (sd 15 deg, K < 0). Continuation along the path from it does not:
    # the first 40% with K3 and p1 held at 0, then 70% with everything the fit frees
    # (measured on case 4, p1 = 0 and -0.001, noise 0 and 0.3 deg: the noise level).
    refined = continued(model, flights, fixed, linear, ((0.4, {"K3": 0.0, "p1": fixed.get("p1", 0.0)}), (0.7, {})))
    return [refined, linear] if refined is not linear else linear


MODEL = Model(
    name="rolling-trim",
    states=("theta", "psi", "phi", "q", "r"),
    coefficients=("p0", "p1", "D", "K", "K3", "trim"),
    vector_field=rolling_trim,
    channels={"theta": "theta", "psi": "psi"},
    constants=("Ix_Iy",),
    unbounded=("phi",),  # the roll angle grows with every turn
    held={"p1": 0.0},
    roles={"p0": "roll-rate", "p1": "roll-acceleration", "D": "damping", "K": "static",
           "K3": "static-cubic", "trim": "trim"},
    start=rolling_trim_start,
    # Every aerodynamic moment (static, trim, damping) is linear in K, K3 and D.
    density_variant=scaled_coefficients(rolling_trim, ("K", "K3", "D")),
    # Case 4's motion with a milder trim (15 deg): at case 4's own 28 deg the
    # linear-theory start leads the corrections into a wrong minimum.
    example=Example({"p0": 0.3, "D": 0.008, "K": 0.1, "K3": -0.03, "trim": 15.0, "theta0": 2.0, "psi0": -3.0,
                     "phi0": 20.0, "q0": 0.02, "r0": -0.03}, stations=40, length=60.0, constants={"Ix_Iy": 1.1},
                    noise=0.1),
    units={
        "p0": "rad/L", "p1": "rad/L^2", "D": "1/L", "K": "1/L^2", "K3": "1/L^2", "trim": "deg",
        "theta0": "deg", "psi0": "deg", "phi0": "deg", "q0": "rad/L", "r0": "rad/L",
    },
    description=(
        "Large-amplitude rolling motion of a body trimmed by a c.g. offset (Chapman & Kirk "
        "case 4): Euler angles psi, theta, phi (yaw-pitch-roll) and body rates q, r along a "
        "straight flight path; roll rate p = p0 + p1 x; restoring moment (K + K3 sin^2 "
        "alpha_t) sin alpha_t toward the velocity, linear damping D, a body-fixed trim moment "
        "that balances it at the trim angle 'trim' (deg), gyroscopic coupling by Ix_Iy. "
        "Valid at any angle of attack while |theta| < 90 deg; theta and psi are measured, phi not."
    ),
)

#: A case-4-like reference (L = ft): ~2.9 roll turns and ~3 pitch cycles over 60 ft,
#: trim 28 deg, resultant angle of attack above 40 deg.
CASE4 = {"p0": 0.3, "p1": 0.0, "D": 0.008, "K": 0.1, "K3": -0.03, "trim": 28.0,
         "theta0": 2.0, "psi0": -3.0, "phi0": 20.0, "q0": 0.02, "r0": -0.03, "Ix_Iy": 1.1}
CASE4_LENGTH = 60.0
CASE4_STATIONS = 40
