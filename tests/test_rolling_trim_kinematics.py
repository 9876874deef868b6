"""``rolling-trim`` against an independent quaternion integration of the same physics.

The model integrates Euler angles (yaw psi, pitch theta, roll phi) and the transverse
body rates q, r. The reference here integrates a unit quaternion (body to inertial)
and the full body angular velocity (p, q, r) with the vector Euler equation
``I w' = M - w x (I w)``, I = diag(Ix/Iy, 1, 1), the roll moment chosen so that
p' = p1; the moments are built from vectors: restoring k (x_b cross u), trim T y_b,
damping -D (0, q, r), with u = R^T X the velocity direction in body axes. theta and
psi are extracted from the quaternion with scipy's ``as_euler("ZYX")``.
"""

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import freeflight as ff  # noqa: E402
from freeflight.models import rolling_trim as rt  # noqa: E402

MODEL = rt.MODEL
STATIONS = np.linspace(0.0, rt.CASE4_LENGTH, rt.CASE4_STATIONS)
AGREE_DEG = 1e-7


def _case(**changes):
    return {**rt.CASE4, **changes}


CASES = {
    "case4": _case(),
    "case4-spin-down": _case(p1=-0.002),
    "spin-up-stiffening": _case(p0=-0.15, p1=0.004, K3=0.04, D=-0.004, trim=20.0, Ix_Iy=0.8,
                                theta0=-8.0, psi0=12.0, phi0=-130.0, q0=-0.05, r0=0.04),
}


# ------------------------------------------------------------------ the JAX model
@jax.jit
def _solve_model(coef, y0, inputs, stations):
    def rhs(x, y, args):
        derivatives = MODEL.vector_field(x, dict(zip(MODEL.states, y)), coef, inputs)
        return jnp.stack([derivatives[s] for s in MODEL.states])

    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs), diffrax.Dopri8(), t0=0.0, t1=stations[-1], dt0=0.01, y0=y0,
        saveat=diffrax.SaveAt(ts=stations),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
        max_steps=200_000,
    )
    return solution.ys


def model_trajectory(case, stations=STATIONS):
    """{state: values at stations} from the model's vector field."""
    coef = {c: jnp.float64(case[c]) for c in MODEL.coefficients}
    y0 = jnp.array([case[s + "0"] for s in MODEL.states], dtype=jnp.float64)
    ys = np.asarray(_solve_model(coef, y0, {"Ix_Iy": jnp.float64(case["Ix_Iy"])}, jnp.asarray(stations)))
    return dict(zip(MODEL.states, ys.T))


# --------------------------------------------------- the independent reference
def _matrix(quaternion):
    """Body-to-inertial rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = quaternion / np.linalg.norm(quaternion)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _reference_rhs(case):
    inertia = np.array([case["Ix_Iy"], 1.0, 1.0])
    s_trim = np.sin(np.radians(case["trim"]))
    trim_moment = (case["K"] + case["K3"] * s_trim**2) * s_trim * np.array([0.0, 1.0, 0.0])

    def rhs(x, y):
        quaternion, omega = y[:4], y[4:]
        u = _matrix(quaternion).T @ np.array([1.0, 0.0, 0.0])  # velocity along inertial X
        k = case["K"] + case["K3"] * (1.0 - u[0] ** 2)
        moment = k * np.cross([1.0, 0.0, 0.0], u) + trim_moment - case["D"] * np.array([0.0, omega[1], omega[2]])
        moment[0] = inertia[0] * case["p1"]  # roll moment that makes p = p0 + p1 x
        domega = (moment - np.cross(omega, inertia * omega)) / inertia
        w, v = quaternion[0], quaternion[1:]
        dquaternion = 0.5 * np.concatenate(([-v @ omega], w * omega + np.cross(v, omega)))
        return np.concatenate((dquaternion, domega))

    return rhs


def reference_trajectory(case, stations=STATIONS):
    """{theta, psi, phi (deg), alpha_t (deg)} at stations from the quaternion integration."""
    start = Rotation.from_euler("ZYX", [case["psi0"], case["theta0"], case["phi0"]], degrees=True)
    x, y, z, w = start.as_quat()
    y0 = np.array([w, x, y, z, case["p0"], case["q0"], case["r0"]])
    sol = solve_ivp(_reference_rhs(case), (0.0, stations[-1]), y0, method="DOP853", t_eval=stations,
                    rtol=1e-12, atol=1e-12)
    assert sol.success, sol.message
    quaternions = sol.y[:4].T
    psi, theta, phi = Rotation.from_quat(quaternions[:, [1, 2, 3, 0]]).as_euler("ZYX", degrees=True).T
    alpha_t = np.degrees([np.arccos(np.clip(_matrix(qq)[0, 0], -1, 1)) for qq in quaternions])
    return {"theta": theta, "psi": psi, "phi": phi, "alpha_t": alpha_t}


def _wrap(angle_deg):
    return (angle_deg + 180.0) % 360.0 - 180.0


# ------------------------------------------------------------------------- tests
@pytest.mark.parametrize("name", CASES)
def test_model_matches_quaternion_reference(name):
    case = CASES[name]
    model, reference = model_trajectory(case), reference_trajectory(case)
    for channel in ("theta", "psi"):
        np.testing.assert_allclose(model[channel], reference[channel], rtol=0, atol=AGREE_DEG, err_msg=channel)
    # the unmeasured roll angle too, modulo full turns
    np.testing.assert_allclose(_wrap(model["phi"] - reference["phi"]), 0.0, rtol=0, atol=AGREE_DEG)


def test_case4_is_large_amplitude_and_rolling():
    case = rt.CASE4
    reference = reference_trajectory(case)
    assert reference["alpha_t"].max() > 40.0
    assert np.abs(reference["theta"]).max() < 70.0  # far from the theta = 90 deg singularity
    turns = (model_trajectory(case)["phi"][-1] - case["phi0"]) / 360.0
    assert 2.0 <= turns <= 4.0
    assert 2.0 <= np.sqrt(case["K"]) * rt.CASE4_LENGTH / (2 * np.pi) <= 5.0  # a few pitch cycles
    assert 25.0 <= case["trim"] <= 30.0 and case["p1"] == MODEL.held["p1"] == 0.0


PLANAR = [(5.0, 0.0, 28.0, -0.03), (-20.0, 0.1, 15.0, 0.05), (45.0, -0.2, 35.0, 0.0)]


@pytest.mark.parametrize("theta0, q0, trim, K3", PLANAR)
def test_no_roll_no_yaw_rate_stays_planar(theta0, q0, trim, K3):
    case = _case(p0=0.0, p1=0.0, psi0=0.0, phi0=0.0, r0=0.0, theta0=theta0, q0=q0, trim=trim, K3=K3)
    model = model_trajectory(case)
    assert np.abs(model["psi"]).max() < 1e-12 and np.abs(model["phi"]).max() < 1e-12
    assert np.abs(model["r"]).max() < 1e-12
    assert np.ptp(model["theta"]) > 5.0  # it does pitch
    # planar pitching: theta'' = -(K + K3 sin^2 theta) sin theta + T - D theta' (rad)
    s_trim = np.sin(np.radians(trim))
    T = (case["K"] + K3 * s_trim**2) * s_trim

    def pitch(x, y):
        return [y[1], -(case["K"] + K3 * np.sin(y[0]) ** 2) * np.sin(y[0]) + T - case["D"] * y[1]]

    sol = solve_ivp(pitch, (0, STATIONS[-1]), [np.radians(theta0), q0], method="DOP853", t_eval=STATIONS,
                    rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model["theta"], np.degrees(sol.y[0]), rtol=0, atol=AGREE_DEG)


@pytest.mark.parametrize("trim, K3", [(10.0, 0.0), (28.0, -0.03), (40.0, 0.05)])
def test_static_equilibrium_sits_at_trim(trim, K3):
    coef = {**{c: rt.CASE4[c] for c in MODEL.coefficients}, "p0": 0.0, "p1": 0.0, "trim": trim, "K3": K3}
    state = {"theta": trim, "psi": 0.0, "phi": 0.0, "q": 0.0, "r": 0.0}
    derivatives = MODEL.vector_field(0.0, state, coef, {"Ix_Iy": rt.CASE4["Ix_Iy"]})
    assert max(abs(float(v)) for v in derivatives.values()) < 1e-15
    # and it is stable: a nose-up disturbance meets a nose-down moment
    disturbed = MODEL.vector_field(0.0, {**state, "theta": trim + 0.1}, coef, {"Ix_Iy": rt.CASE4["Ix_Iy"]})
    assert float(disturbed["q"]) < 0.0


@pytest.mark.parametrize("phi0", [0.0, 90.0, -135.0])
def test_damped_motion_settles_at_trim_in_the_offset_plane(phi0):
    # heavy damping, no roll: wherever the offset plane points, alpha_t -> trim
    case = _case(p0=0.0, p1=0.0, D=0.8, phi0=phi0, theta0=3.0, psi0=-2.0, q0=0.0, r0=0.0)
    stations = np.linspace(0.0, 400.0, 40)
    reference = reference_trajectory(case, stations)
    assert abs(reference["alpha_t"][-1] - case["trim"]) < 1e-6
    model = model_trajectory(case, stations)
    np.testing.assert_allclose(model["theta"], reference["theta"], rtol=0, atol=AGREE_DEG)
    np.testing.assert_allclose(model["psi"], reference["psi"], rtol=0, atol=AGREE_DEG)


def test_model_definition():
    assert MODEL.name == "rolling-trim"
    assert MODEL.channel_names == ("theta", "psi") and MODEL.constants == ("Ix_Iy",)
    assert dict(MODEL.held) == {"p1": 0.0}
    assert set(MODEL.units) == set(MODEL.parameters)
    assert set(rt.CASE4) == set(MODEL.parameters) | {"Ix_Iy"}
    roles = {r: c for c, r in MODEL.roles.items()}
    assert roles == {"roll-rate": "p0", "roll-acceleration": "p1", "damping": "D", "static": "K",
                     "static-cubic": "K3", "trim": "trim"}


class _Flight:
    def __init__(self, name, x, columns):
        self.name, self.x, self._columns = name, x, columns

    def channel(self, name):
        return self._columns[name]


def test_start_is_a_rough_case4_start():
    model = model_trajectory(rt.CASE4)
    theta = model["theta"].copy()
    theta[7] = np.nan  # a missing station
    flight = ff.Flight("r1", STATIONS, {"theta": theta, "psi": model["psi"],
                                        "Ix_Iy": np.full(STATIONS.size, rt.CASE4["Ix_Iy"])})
    refined, start = MODEL.start(MODEL, ff.Flights([flight]), {"p1": 0.0})  # continuation, then linear theory
    names = (set(MODEL.coefficients) - {"p1"}) | {f"{ic}[r1]" for ic in MODEL.initial_conditions}
    assert set(start) == names and all(np.isfinite(v) for v in start.values())
    assert start["p0"] == pytest.approx(rt.CASE4["p0"], rel=0.3)
    assert start["K"] == pytest.approx(rt.CASE4["K"], rel=0.5)
    assert start["trim"] == pytest.approx(rt.CASE4["trim"], abs=10.0)
    assert start["theta0[r1]"] == pytest.approx(rt.CASE4["theta0"], abs=10.0)
    # The continuation lands on the truth of these exact data (one missing station).
    assert set(refined) == names
    for name in ("p0", "K", "K3", "D", "trim"):
        assert refined[name] == pytest.approx(rt.CASE4[name], rel=1e-3, abs=1e-5)
    fixed = MODEL.start(MODEL, ff.Flights([flight]), {"p0": 0.3, "p1": 0.0})
    assert all("p0" not in s and "p1" not in s for s in (fixed if isinstance(fixed, list) else [fixed]))


def test_the_continuation_fits_integrate_as_the_fit_they_start(monkeypatch):
    """The start's continuation fits take the integrator of the fit whose start they
    make (a user's ``Integrator(blow_up=1e6)`` in notebook 04: there the last stage
    then runs the fit's own compiled corrections); other tolerances here, so that
    this test compiles nothing new."""
    from freeflight import _fit, _start

    model = model_trajectory(rt.CASE4)
    flight = ff.Flight("r1", STATIONS, {"theta": model["theta"], "psi": model["psi"],
                                        "Ix_Iy": np.full(STATIONS.size, rt.CASE4["Ix_Iy"])})
    seen, fit = [], _fit.fit
    monkeypatch.setattr(_fit, "fit", lambda *args, **options: seen.append(options["integrator"]) or fit(*args, **options))
    integrator = ff.Integrator(rtol=1e-7, atol=1e-7)
    ff.Problem.build(MODEL, ff.Flights([flight]), integrator=integrator).start_candidates()
    assert len(seen) == 2 and all(i == integrator for i in seen)
    assert _start._INTEGRATOR.get() is None  # only while the start is made
