"""A user model's mistakes are caught when the `Model` is built, in one line.

`Model.__post_init__` traces the vector field, `observe` and `density_variant` once on
scalar placeholders (`jax.eval_shape`); a misspelled name, a wrong returned key, shape
or type, or a Python/NumPy operation on a traced value raises a one-line `ModelError`
naming the model, the function and the offending name, instead of a JAX traceback at
fit time. Every catalog model, its diagnosis extension, and a valid model that
branches with ``jnp.where`` / ``jax.lax`` build fine.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import freeflight as ff

STATES = ("alpha", "dalpha")
COEFFICIENTS = ("C1", "C2", "C3", "C4")


def good(x, state, coef, inputs):
    a, da = state["alpha"], state["dalpha"]
    restoring = jnp.where(a > 0, coef["C3"], coef["C3"] + coef["C4"] * a**2)  # a branch, written for JAX
    damping = jax.lax.cond(da > 0, lambda: coef["C1"], lambda: coef["C1"] + coef["C2"] * a**2)
    return {"alpha": da, "dalpha": -damping * da - restoring * a * jnp.cos(inputs["Ix_Iy"] * 0.0)}


def field(derivative):
    """A pitch-cubic-like vector field whose ``dalpha`` is ``derivative(x, a, da, coef, inputs)``."""

    def vector_field(x, state, coef, inputs):
        a, da = state["alpha"], state["dalpha"]
        return {"alpha": da, "dalpha": derivative(x, a, da, coef, inputs)}

    return vector_field


def model(**changes):
    arguments = dict(name="mine", states=STATES, coefficients=COEFFICIENTS, vector_field=good,
                     channels={"alpha": "alpha"}, constants=("Ix_Iy",))
    return ff.Model(**{**arguments, **changes})


def observe_alpha(x, state, coef, inputs):
    return {"alpha": state["alpha"], "bta": state["dalpha"]}


def returns_list(x, state, coef, inputs):
    return [state["dalpha"], -coef["C3"] * state["alpha"]]


def wrong_keys(x, state, coef, inputs):
    return {"alpha": state["dalpha"], "dalph": -coef["C3"] * state["alpha"]}


def density_misspelt(x, state, coef, inputs):
    return good(x, state, {**coef, "C3": coef["C3"] * (1.0 + coef["rho_gradiant"] * x)}, inputs)


TRACED = "uses a Python/NumPy operation on a traced value"

BROKEN = {
    "misspelled coefficient": (dict(vector_field=field(lambda x, a, da, c, i: -c["C33"] * a)),
                               ["vector field", "coef['C33']", "not a coefficient", "C1, C2, C3, C4"]),
    "misspelled state": (dict(vector_field=lambda x, s, c, i: {"alpha": s["dalpa"], "dalpha": -c["C3"] * s["alpha"]}),
                         ["vector field", "state['dalpa']", "not a state", "alpha, dalpha"]),
    "misspelled input": (dict(vector_field=field(lambda x, a, da, c, i: -c["C3"] * i["Ix_Iz"] * a)),
                         ["vector field", "inputs['Ix_Iz']", "not a known input", "Ix_Iy"]),
    "wrong returned keys": (dict(vector_field=wrong_keys), ["vector field", "dalph", "missing: 'dalpha'"]),
    "(3,) derivative": (dict(vector_field=field(lambda x, a, da, c, i: -c["C3"] * a * jnp.ones(3))),
                        ["vector field", "shape (3,)", "'dalpha'"]),
    "string derivative": (dict(vector_field=field(lambda x, a, da, c, i: "fast")),
                          ["vector field", "str", "'dalpha'", "not a number"]),
    "returns a list": (dict(vector_field=returns_list), ["vector field", "must return a dict", "list"]),
    "float() on a traced value": (dict(vector_field=field(lambda x, a, da, c, i: -float(c["C3"]) * a)),
                                  ["vector field", TRACED, "ConcretizationTypeError"]),
    "if on a traced value": (dict(vector_field=field(lambda x, a, da, c, i: -a if a > 0 else a)),
                             ["vector field", TRACED, "TracerBoolConversionError"]),
    "np.sin on a traced value": (dict(vector_field=field(lambda x, a, da, c, i: -np.sin(a))),
                                 ["vector field", TRACED, "TracerArrayConversionError"]),
    "math.sin on a traced value": (dict(vector_field=field(lambda x, a, da, c, i: -math.sin(a))),
                                   ["vector field", TRACED]),
    "complex derivative": (dict(vector_field=field(lambda x, a, da, c, i: 1j * a)),
                           ["vector field", "complex", "'dalpha'"]),
    "other exception": (dict(vector_field=field(lambda x, a, da, c, i: jnp.ones(3) + jnp.ones(2))),
                        ["vector field", "raised TypeError", "(3,), (2,)"]),
    "observe returns a wrong channel": (dict(channels=("alpha", "beta"), observe=observe_alpha),
                                        ["observe", "'bta'", "missing: 'beta'"]),
    "observe misspells a state": (dict(channels=("alpha",), observe=lambda x, s, c, i: {"alpha": s["alfa"]}),
                                  ["observe", "state['alfa']", "not a state"]),
    "density variant misspells the gradient": (dict(density_variant=density_misspelt),
                                               ["density variant", "coef['rho_gradiant']", "rho_gradient"]),
    "density variant scales a misspelled coefficient": (
        dict(density_variant=ff.extensions.scaled_coefficients(good, ("C1", "C33"))),
        ["density variant", "coef['C33']", "not a coefficient"]),
    "vector field is not a function": (dict(vector_field=None), ["vector_field", "NoneType"]),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_a_broken_model_fails_when_built_in_one_line(case):
    changes, expected = BROKEN[case]
    with pytest.raises(ff.ModelError) as caught:
        model(**changes)
    message = str(caught.value)
    assert "\n" not in message, message
    assert message.startswith("model 'mine': "), message
    for part in expected:
        assert part in message, f"{part!r} not in {message!r}"
    error = caught.value  # the JAX trace is cut: raised `from None`
    assert error.__cause__ is None and (error.__context__ is None or error.__suppress_context__)


def test_the_message_points_at_the_user_line():
    with pytest.raises(ff.ModelError, match=r"test_model_errors\.py:\d+"):
        model(vector_field=field(lambda x, a, da, c, i: -c["C33"] * a))


def test_a_name_read_from_the_wrong_dict_says_where_it_belongs():
    with pytest.raises(ff.ModelError, match=r"coef\['alpha'\], which is not a coefficient \(it is a state\)"):
        model(vector_field=field(lambda x, a, da, c, i: -c["alpha"]))


@pytest.mark.parametrize("name", ff.models.names())
def test_every_catalog_model_and_its_diagnosis_extension_build(name):
    catalog = ff.models.get(name)
    rebuilt = catalog.replace(name=name + "-copy")
    assert rebuilt.vector_field is catalog.vector_field
    extended = ff.extensions.extended(catalog)
    assert extended.coefficients[: len(catalog.coefficients)] == catalog.coefficients


def test_a_valid_user_model_with_jnp_where_and_lax_builds():
    mine = model(density_variant=ff.extensions.scaled_coefficients(good, ("C1", "C3")),
                 observe=lambda x, s, c, i: {"alpha": s["alpha"], "rate": s["dalpha"] * 1.0},
                 channels=("alpha", "rate"))
    assert mine.channel_names == ("alpha", "rate")
    # A KeyError the user catches (an optional coefficient) is not a mistake.
    optional = model(vector_field=field(lambda x, a, da, c, i: -c["C3"] * a - c.get("M", 0.0) * da))
    assert optional.name == "mine"


def test_the_check_works_with_x64_off():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        model()
        with pytest.raises(ff.ModelError, match=r"coef\['C33'\]"):
            model(vector_field=field(lambda x, a, da, c, i: -c["C33"] * a))
    finally:
        jax.config.update("jax_enable_x64", previous)
