"""`UnrolledTsit5` (the default solver) is diffrax's Tsit5 with its stages written
out: the same steps, states, dense output and forward-mode sensitivities, to
rounding, on every catalog model with constant inputs and through a jump."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import freeflight as ff
from freeflight._simulate import flight_functions
from problems import GEMINI, TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY

CASES = [
    pytest.param("pitch-cubic", {**GEMINI, "alpha0": 12.0, "dalpha0": 0.3}, {}, id="eq2"),
    pytest.param("tricyclic", {**TRICYCLIC, **TRICYCLIC_IC}, {"Ix_Iy": TRICYCLIC_IX_IY}, id="eq9"),
]


def _integrate(solver, name, values, constants, *, jump_ts=None, adjoint=diffrax.RecursiveCheckpointAdjoint()):
    model = ff.models.get(name)
    values = {**model.held, **values}

    def solve(coefficients, initial):
        field, _ = flight_functions(model, coefficients, jnp.array([constants[c] for c in model.constants]),
                                    jnp.zeros((0, 2)), jnp.zeros((0, 1, 4)))
        return diffrax.diffeqsolve(
            diffrax.ODETerm(lambda s, y, args: field(s, y)), solver, 0.0, 200.0, None, initial,
            saveat=diffrax.SaveAt(ts=jnp.linspace(5.0, 200.0, 37)),  # between steps: dense output
            stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8, jump_ts=jump_ts),
            adjoint=adjoint)

    coefficients = jnp.array([values[c] for c in model.coefficients])
    initial = jnp.array([values[s + "0"] for s in model.states])
    return solve, coefficients, initial


@pytest.mark.parametrize("name, values, constants", CASES)
@pytest.mark.parametrize("jump_ts", [None, (50.0, 120.0)], ids=["no-jump", "jumps"])
def test_same_steps_and_states_as_diffrax_tsit5(name, values, constants, jump_ts):
    solutions = []
    for solver in (diffrax.Tsit5(), ff.UnrolledTsit5()):
        solve, coefficients, initial = _integrate(solver, name, values, constants,
                                                  jump_ts=None if jump_ts is None else jnp.array(jump_ts))
        solutions.append(jax.jit(solve)(coefficients, initial))
    reference, unrolled = solutions
    assert int(unrolled.stats["num_steps"]) == int(reference.stats["num_steps"])
    assert int(unrolled.stats["num_accepted_steps"]) == int(reference.stats["num_accepted_steps"])
    scale = np.abs(np.asarray(reference.ys)).max()
    np.testing.assert_allclose(unrolled.ys, reference.ys, rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("name, values, constants", CASES)
def test_same_forward_mode_sensitivities_as_diffrax_tsit5(name, values, constants):
    jacobians = []
    for solver in (diffrax.Tsit5(), ff.UnrolledTsit5()):
        solve, coefficients, initial = _integrate(solver, name, values, constants, adjoint=diffrax.ForwardMode())
        jacobians.append(jax.jit(jax.jacfwd(lambda c, y0: solve(c, y0).ys, argnums=(0, 1)))(coefficients, initial))
    for reference, unrolled in zip(*jacobians):
        scale = np.abs(np.asarray(reference)).max()
        np.testing.assert_allclose(unrolled, reference, rtol=0, atol=1e-11 * scale)


def test_default_integrator_uses_unrolled_tsit5():
    assert ff.Integrator().solver is None and isinstance(ff.Integrator().stepper, ff.UnrolledTsit5)
    assert isinstance(ff.Integrator(solver=diffrax.Tsit5()).stepper, diffrax.Tsit5)
    # the default named is the default: one program, one key (it compiled twice before)
    assert ff.Integrator(solver=ff.UnrolledTsit5()) == ff.Integrator()
    assert ff.Integrator(solver=diffrax.Tsit5()) != ff.Integrator()
