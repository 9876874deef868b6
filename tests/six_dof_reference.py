"""An independent six-degree-of-freedom integration for the tests of `six-dof` and
`point-mass`, written from docs/models_six_dof.md with SciPy and NumPy only.

It shares nothing with the package's formulation: time is the independent variable
(the stations are found as the roots of X(t) = x on the dense output), the
orientation is a quaternion of the *rolling* body, and the rotation follows Euler's
equations in body axes (``I dw/dt + w x (I w) = M``), where the package integrates
the body axis and the angular momentum in the range frame with x as the variable.
Forces and moments are the documented ones, evaluated in the range frame.

Frame: X down range, Y right, Z down, gravity +Z. SI units.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

DEG = np.pi / 180.0
G = 9.80665


def quaternion_of(psi, theta, phi=0.0):
    """Unit quaternion (w, x, y, z) of the aerospace Z-Y-X rotation (yaw, pitch, roll), body to range."""
    cy, sy = np.cos(psi / 2), np.sin(psi / 2)
    cp, sp = np.cos(theta / 2), np.sin(theta / 2)
    cr, sr = np.cos(phi / 2), np.sin(phi / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def rotation(q):
    """Body-to-range rotation matrix of quaternion q (normalised here)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def loads_of(c, k):
    """``loads(u, v, w, ex, ey, ez, spin, tx, ty, tz) -> (force, moment)`` in the
    range frame, the documented force and moment model for coefficients `c` and
    constants `k`, in scalar Python arithmetic (the rolling body needs ~10^5 steps:
    numpy's small-array overhead would dominate). Velocity (u, v, w), body axis
    (ex, ey, ez), spin, transverse angular velocity (tx, ty, tz)."""
    rho, d = k["rho"], k["diameter"]
    area = math.pi * d * d / 4
    cx0, cx2, cna, cma = c["CX0"], c.get("CX2", 0.0), c.get("CNa", 0.0), c.get("Cma", 0.0)
    cmq, cypa, cnpa, clp = c.get("Cmq", 0.0), c.get("CYpa", 0.0), c.get("Cnpa", 0.0), c.get("Clp", 0.0)

    def loads(u, v, w, ex, ey, ez, spin, tx, ty, tz):
        speed = math.sqrt(u * u + v * v + w * w)
        qs = 0.5 * rho * speed * speed * area
        along = u * ex + v * ey + w * ez
        fx, fy, fz = u - along * ex, v - along * ey, w - along * ez  # cross flow
        sin2 = (fx * fx + fy * fy + fz * fz) / (speed * speed)
        cx, cy, cz = v * ez - w * ey, w * ex - u * ez, u * ey - v * ex  # V x e
        ratio = spin * d / speed
        axial = cx0 + cx2 * sin2
        force = (qs * (-axial * ex - cna * fx / speed + cypa * ratio * cx / speed),
                 qs * (-axial * ey - cna * fy / speed + cypa * ratio * cy / speed),
                 qs * (-axial * ez - cna * fz / speed + cypa * ratio * cz / speed))
        moment = (qs * d * (cma * cx / speed + cmq * d / speed * tx + cnpa * ratio * fx / speed + clp * ratio * ex),
                  qs * d * (cma * cy / speed + cmq * d / speed * ty + cnpa * ratio * fy / speed + clp * ratio * ey),
                  qs * d * (cma * cz / speed + cmq * d / speed * tz + cnpa * ratio * fz / speed + clp * ratio * ez))
        return force, moment

    return loads


def six_dof(values, constants, stations, rtol=1e-12, atol=1e-13):
    """``{t, y, z, theta, psi, phi}`` at the stations (m) for the unknowns of `six-dof`
    (``phi0`` of `six-dof-roll` defaults to 0; ``phi`` is the quaternion's roll angle
    of the yaw-pitch-roll sequence, in (-180, 180] deg)."""
    c, k = values, constants
    m, ix, iy = k["mass"], k["Ix"], k["Iy"]
    g = values.get("g", G)
    theta, psi = values["theta0"] * DEG, values["psi0"] * DEG
    q0 = quaternion_of(psi, theta, values.get("phi0", 0.0) * DEG)
    R0 = rotation(q0)
    e0 = R0[:, 0]
    u0 = values["u0"]
    e_theta = np.array([-np.sin(theta) * np.cos(psi), -np.sin(theta) * np.sin(psi), -np.cos(theta)])
    e_psi = np.array([-np.cos(theta) * np.sin(psi), np.cos(theta) * np.cos(psi), 0.0])
    de_dt = u0 * (e_theta * values["dtheta0"] + e_psi * values["dpsi0"]) * DEG
    omega = values["p0"] * e0 + np.cross(e0, de_dt)  # range frame
    omega_body = R0.T @ omega
    y0 = np.concatenate([[values["t0"] * 0.0, 0.0, values["y0"], values["z0"]],
                         [u0, values["v0"], values["w0"]], q0, omega_body])

    loads = loads_of(c, k)

    def rhs(time, s):
        u, v, w, qw, qx, qy, qz, p, qq, r = (float(a) for a in s[4:14])
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
        r11, r12, r13 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r21, r22, r23 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r31, r32, r33 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        ex, ey, ez = r11, r21, r31
        wx = r11 * p + r12 * qq + r13 * r  # angular velocity, range frame
        wy = r21 * p + r22 * qq + r23 * r
        wz = r31 * p + r32 * qq + r33 * r
        spin = wx * ex + wy * ey + wz * ez
        (Fx, Fy, Fz), (Mx, My, Mz) = loads(u, v, w, ex, ey, ez, spin, wx - spin * ex, wy - spin * ey,
                                           wz - spin * ez)
        M1 = r11 * Mx + r21 * My + r31 * Mz  # body axes: R^T M
        M2 = r12 * Mx + r22 * My + r32 * Mz
        M3 = r13 * Mx + r23 * My + r33 * Mz
        return [1.0, u, v, w, Fx / m, Fy / m, Fz / m + g,
                0.5 * (-qx * p - qy * qq - qz * r), 0.5 * (qw * p + qy * r - qz * qq),
                0.5 * (qw * qq - qx * r + qz * p), 0.5 * (qw * r + qx * qq - qy * p),
                M1 / ix, (M2 - r * p * (ix - iy)) / iy, (M3 - p * qq * (iy - ix)) / iy]

    stations = np.asarray(stations, dtype=float)
    t_end = 1.5 * stations[-1] / u0 + 0.01
    solution = solve_ivp(rhs, (0.0, t_end), y0, method="DOP853", rtol=rtol, atol=atol, dense_output=True)
    assert solution.success, solution.message
    out = {name: [] for name in ("t", "y", "z", "theta", "psi", "phi")}
    for x in stations:
        time = 0.0 if x == 0 else brentq(lambda s: solution.sol(s)[1] - x, 0.0, t_end, xtol=1e-15, rtol=1e-15)
        s = solution.sol(time)
        R = rotation(s[7:11])
        e = R[:, 0]
        out["t"].append(values["t0"] + time)
        out["y"].append(s[2])
        out["z"].append(s[3])
        out["theta"].append(np.arcsin(-e[2]) / DEG)
        out["psi"].append(np.arctan2(e[1], e[0]) / DEG)
        out["phi"].append(np.arctan2(R[2, 1], R[2, 2]) / DEG)
    return {name: np.array(v) for name, v in out.items()}


def point_mass(values, constants, stations, rtol=1e-12, atol=1e-13):
    """``{t, y, z}`` of a point mass with drag ``CX0`` along the velocity."""
    k = constants
    g = values.get("g", G)

    def rhs(time, s):
        V = s[3:6]
        speed = np.linalg.norm(V)
        qs = 0.5 * k["rho"] * speed**2 * np.pi * k["diameter"] ** 2 / 4
        dV = -qs * values["CX0"] * V / speed / k["mass"] + np.array([0.0, 0.0, g])
        return np.concatenate([V, dV])

    u0 = values["u0"]
    y0 = np.array([0.0, values["y0"], values["z0"], u0, values["v0"], values["w0"]])
    t_end = 1.5 * stations[-1] / u0 + 0.01
    solution = solve_ivp(rhs, (0.0, t_end), y0, method="DOP853", rtol=rtol, atol=atol, dense_output=True)
    assert solution.success, solution.message
    out = {"t": [], "y": [], "z": []}
    for x in stations:
        time = 0.0 if x == 0 else brentq(lambda s: solution.sol(s)[0] - x, 0.0, t_end, xtol=1e-15, rtol=1e-15)
        s = solution.sol(time)
        out["t"].append(values["t0"] + time)
        out["y"].append(s[1])
        out["z"].append(s[2])
    return {name: np.array(v) for name, v in out.items()}
