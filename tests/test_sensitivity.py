"""Forward-mode sensitivities reproduce the paper's hand-derived Eq. 5 (and its Eq. 9
analogue) at every station; finite differences do not, and their error depends on
the step (the paper's reason for abandoning them)."""

import numpy as np
import pytest

import freeflight as ff
import reference_equations as ref
from freeflight._sensitivity import finite_difference
from problems import GEMINI, TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY

TIGHT = ff.Integrator(rtol=1e-10, atol=1e-10)

CASES = [
    pytest.param(
        "pitch-cubic", GEMINI, {"alpha0": 10.0, "dalpha0": 0.5}, {}, np.linspace(0, 200, 24), id="eq2-gemini"
    ),
    pytest.param(
        "pitch-cubic", GEMINI, {"alpha0": 20.0, "dalpha0": -0.4}, {}, np.linspace(5, 200, 24), id="eq2-large"
    ),
    pytest.param(
        "tricyclic", TRICYCLIC, TRICYCLIC_IC, {"Ix_Iy": TRICYCLIC_IX_IY}, np.linspace(0, 300, 40), id="eq9"
    ),
]


def _reference(name, coef, ic, constants, x):
    if name == "pitch-cubic":
        alpha, partials = ref.pitch_cubic(coef, ic, x)
        return {"alpha": (alpha, partials, ref.PITCH_CUBIC_UNKNOWNS)}
    alpha, beta, pa, pb = ref.tricyclic(coef, ic, constants["Ix_Iy"], x)
    return {"alpha": (alpha, pa, ref.TRICYCLIC_UNKNOWNS), "beta": (beta, pb, ref.TRICYCLIC_UNKNOWNS)}


@pytest.mark.parametrize("name, coef, ic, constants, x", CASES)
def test_forward_mode_matches_hand_derived_sensitivity_equations(name, coef, ic, constants, x):
    model = ff.models.get(name)
    observed, partials = ff.jacobian(model, {**coef, **ic}, x, constants=constants, integrator=TIGHT)
    for channel, (values, reference, unknowns) in _reference(name, coef, ic, constants, x).items():
        np.testing.assert_allclose(observed[channel], values, rtol=0, atol=1e-7 * np.abs(values).max())
        for j, unknown in enumerate(unknowns):
            scale = np.abs(reference[:, j]).max()
            error = np.abs(partials[channel][unknown] - reference[:, j]).max() / scale
            assert error < 1e-7, f"d{channel}/d{unknown}: relative error {error:.2e}"


def test_finite_difference_error_depends_on_step():
    """Central differences have a V-shaped error in the step: truncation (the perturbed
    motion is another motion) at large steps, differences of integration error at
    small ones. Forward mode has neither. Measured (B5): at tolerance 1e-10, forward
    1.4e-9; differences 3.7e-1 (step 1e-1), 1.6e-8 (1e-6, the best), 2.5e-4 (1e-10).
    The best difference's error is rounding's luck: on 2026-12-25 it was 9.9e-9 (7x
    forward's) on jax 0.10.2 and 6.6e-9 (4.8x) on jax 0.8.3, so the margin asked is 3x."""
    model = ff.models.get("pitch-cubic")
    x = np.linspace(0, 200, 24)
    ic = {"alpha0": 10.0, "dalpha0": 0.5}
    _, reference, unknowns = _reference("pitch-cubic", GEMINI, ic, {}, x)["alpha"]

    def worst(partials):
        return max(np.abs(partials[u] - reference[:, j]).max() / np.abs(reference[:, j]).max()
                   for j, u in enumerate(unknowns))

    errors = {
        step: worst(finite_difference(model, {**GEMINI, **ic}, x, relative_step=step, integrator=TIGHT)["alpha"])
        for step in (1e-1, 1e-3, 1e-6, 1e-10)
    }
    forward = worst(ff.jacobian(model, {**GEMINI, **ic}, x, integrator=TIGHT)[1]["alpha"])
    assert forward < 1e-7
    assert errors[1e-1] > 1e-2
    assert errors[1e-10] > 1e-5
    assert min(errors.values()) > 3 * forward, (errors, forward)
