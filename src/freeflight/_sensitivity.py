"""Parametric differentiation: the Jacobian of the observed channels along a flight.

``jacobian`` differentiates the diffrax solution in forward mode. This is exactly the
paper's method (Eq. 5 and 6): JAX pushes the tangent of every unknown through each
Runge-Kutta stage, which integrates the sensitivity equations alongside the motion
with the same steps, instead of a hand derivation. The tests check it against the
hand-derived Eq. 5 system and against finite differences; `finite_difference` is
here for that comparison (and to show why the paper abandoned it).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ._interpolate import padded_spline
from ._model import Model
from ._simulate import Integrator, solve_flight
from ._cache import quiet_jit


def _single_flight_inputs(model, x, constants, profiles):
    constants, profiles = dict(constants or {}), dict(profiles or {})
    width = max([len(profiles[n][0]) for n in model.profiles] or [2])
    parts = [padded_spline(np.asarray(profiles[n][0]), np.asarray(profiles[n][1]), width) for n in model.profiles]
    return (
        jnp.asarray(np.asarray(x, dtype=float)),
        jnp.array([constants[c] for c in model.constants], dtype=float),
        jnp.asarray(np.array([k for k, _ in parts]).reshape(len(parts), width)),
        jnp.asarray(np.array([s for _, s in parts]).reshape(len(parts), width - 1, 4)),
    )


@quiet_jit
def _observed_and_jacobian(model, integrator, vector, x, constants, knots, splines):
    n_coef = len(model.coefficients)

    def observed(v):
        out = solve_flight(model, integrator, v[:n_coef], v[n_coef:], x, constants, knots, splines)[1]
        return out, out

    jac, out = jax.jacfwd(observed, has_aux=True)(vector)
    return out, jac


def jacobian(
    model: Model | str,
    values: Mapping[str, float],
    x,
    *,
    constants: Mapping[str, float] | None = None,
    profiles: Mapping[str, tuple] | None = None,
    integrator: Integrator = Integrator(),
) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
    """Observed channels at `x` and their partial derivatives, by forward mode.

    **Arguments:** as `simulate` (`values` gives every coefficient and initial
    condition by base name; held coefficients default to their held value).

    **Returns:** ``(observed, partials)`` with ``observed[channel]`` of shape (S,) and
    ``partials[channel][parameter]`` of shape (S,): d channel / d parameter at every
    station, for every coefficient and initial condition of the model.
    """
    from .models import get

    model = get(model)
    values = {**model.held, **values}
    vector = jnp.array([values[n] for n in model.parameters], dtype=float)
    out, jac = _observed_and_jacobian(model, integrator, vector, *_single_flight_inputs(model, x, constants, profiles))
    out, jac = np.asarray(out), np.asarray(jac)
    observed = {c: out[:, k] for k, c in enumerate(model.channel_names)}
    partials = {
        c: {n: jac[:, k, j] for j, n in enumerate(model.parameters)} for k, c in enumerate(model.channel_names)
    }
    return observed, partials


def finite_difference(
    model: Model | str,
    values: Mapping[str, float],
    x,
    *,
    relative_step: float,
    constants: Mapping[str, float] | None = None,
    profiles: Mapping[str, tuple] | None = None,
    integrator: Integrator = Integrator(),
) -> dict[str, dict[str, np.ndarray]]:
    """Central finite-difference partials (same layout as `jacobian`'s second output).

    Each parameter is perturbed by ``relative_step * |value|`` (``relative_step`` when
    the value is 0).
    """
    from ._simulate import simulate

    values = {**model.held, **values}
    kwargs = dict(constants=constants, profiles=profiles, integrator=integrator)
    partials = {c: {} for c in model.channel_names}
    for name in model.parameters:
        step = relative_step * (abs(values[name]) or 1.0)
        up = simulate(model, {**values, name: values[name] + step}, x, **kwargs)
        down = simulate(model, {**values, name: values[name] - step}, x, **kwargs)
        for c in model.channel_names:
            partials[c][name] = (up[c] - down[c]) / (2 * step)
    return partials
