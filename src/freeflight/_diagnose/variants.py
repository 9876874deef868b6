"""Extended models for diagnosis: channel biases and a density gradient, held at null.

Two built-in extensions change the equations rather than the parameter layout:

- ``channel-bias``: a constant offset ``bias_<channel>`` added to a measured channel
  (a misaligned reference or a zero error of the angle measurement);
- ``density-variation``: the aerodynamic terms multiplied by ``1 + rho_gradient * x``,
  a density (or dynamic-pressure) ratio that changes linearly along the path, for data
  that carry no density profile (compare the paper's Eq. 10, where rho(x) is known).

Both are built into one *extended model* per model: the model's coefficients plus
every bias and the gradient, all held at 0. Held at 0 it computes exactly what the
model computes, so it can stand in for the model in every candidate of a search; this
is what lets all candidates of one search round share one compiled, batched solve
(a different `Model` object would compile anew). The extended model of a model is
built once and cached.

Which terms are aerodynamic is model knowledge: the density variant of a model is its
field `Model.density_variant`, a vector field that reads ``coef["rho_gradient"]``
(each catalog model file defines its own).
"""

from __future__ import annotations

from collections.abc import Callable

from .._model import DENSITY_GRADIENT as GRADIENT
from .._model import Model
from .._model import scaled_coefficients as scaled_coefficients  # noqa: F401  (re-exported)

EXTENDED_SUFFIX = "+extensions"

# Caches, not registries: one extended model per model object, so that every
# candidate of a search shares one compiled program.
_EXTENDED: dict[Model, Model] = {}  # model -> its extended model
_ORIGINAL: dict[Model, Model] = {}  # extended model -> the model it extends


def bias_name(channel: str) -> str:
    """The offset coefficient of `channel`: ``bias_alpha`` for ``alpha``."""
    return f"bias_{channel}"


def original(model: Model) -> Model:
    """The model an extended model extends (the model itself otherwise)."""
    return _ORIGINAL.get(model, model)


def density_variant(model: Model) -> Callable | None:
    """The density variant of `model` (`Model.density_variant`; None if it has none,
    or takes a density profile already)."""
    if "density" in model.profiles:
        return None
    return original(model).density_variant


def own_start(model: Model):
    """A start for a variant of `model` that runs the model's own heuristic on the
    model itself (its own names), or None where the model has none."""
    if model.start is None:
        return None

    def start(_, flights, fixed):
        return model.start(model, flights, fixed)

    return start


def extended(model: Model) -> Model:
    """`model` plus a held-at-0 bias per channel and (where registered) a held-at-0
    density gradient; built once per model. An extended model is its own extension."""
    if model in _ORIGINAL:
        return model
    if model in _EXTENDED:
        return _EXTENDED[model]
    taken = set(model.coefficients) | set(model.initial_conditions) | set(model.inputs) | set(model.states)
    biases = tuple(b for b in (bias_name(c) for c in model.channel_names) if b not in taken and b.isidentifier())
    variant = density_variant(model) if GRADIENT not in taken else None
    extras = biases + ((GRADIENT,) if variant is not None else ())
    channel_of_bias = {bias_name(c): c for c in model.channel_names}

    def observe(x, state, coef, inputs):
        observed = dict(model.observation(x, state, coef, inputs))
        for bias in biases:
            observed[channel_of_bias[bias]] = observed[channel_of_bias[bias]] + coef[bias]
        return observed

    units = dict(model.units)
    for bias in biases:
        channel = channel_of_bias[bias]
        state = model.channels.get(channel) if hasattr(model.channels, "get") else None
        units[bias] = model.units.get(f"{state}0", "deg")
    if variant is not None:
        units[GRADIENT] = "1/L"
    result = model.replace(
        name=model.name + EXTENDED_SUFFIX,
        coefficients=model.coefficients + extras,
        vector_field=variant if variant is not None else model.vector_field,
        channels=model.channel_names,
        observe=observe,
        held={**model.held, **{e: 0.0 for e in extras}},
        roles={**model.roles, **{b: "bias" for b in biases}, **({GRADIENT: "density-gradient"} if variant else {})},
        start=own_start(model),
        batch_start=None,
        density_variant=None,
        mach_variant=None,
        units=units,
        description=(f"{model.name} with diagnosis extensions held at 0 unless freed: "
                     f"{', '.join(extras) or 'none'}. " + model.description),
    )
    _EXTENDED[model] = result
    _ORIGINAL[result] = model
    return result
