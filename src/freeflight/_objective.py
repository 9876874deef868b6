"""The function optimistix minimises in the differential corrections: a member's
residuals in scaled unknowns u (``theta = start + scale * u``, `Frame`), with its
Jacobian as ``aux`` and a JVP that multiplies by that materialised Jacobian, so that
a solver applying the linearisation several times per step replays a matrix
product, not the integration (`Objective`); and `ShapedObjective`, its outputs'
shapes and linearisation without the integration, for optimistix's ``init``.

Only tracing the corrections' programs uses this module (`freeflight._corrections`
imports it there).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from ._evaluate import Evaluation, Member, evaluator, local_values


class Frame(eqx.Module):
    """Where a member is evaluated: theta = `start` + `scale` * u."""

    start: jax.Array  # (p,)
    scale: jax.Array  # (p,)
    member: Member


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _scaled(evaluation: Evaluation, batched: bool, u, frame: Frame):
    """``(r, dr/du)`` at u; the Jacobian is an output (for the solver's `aux`), not
    differentiated. `batched`: as `evaluator`'s."""
    return _scaled_evaluation(evaluation, batched, u, frame)


def _scaled_evaluation(evaluation, batched, u, frame):
    m = frame.member
    theta = frame.start + frame.scale * u
    residuals, jacobian = evaluator(evaluation, batched)(theta, m.fixed, m.coefficient_slots, m.initial_slots, m.data)
    if evaluation.local:
        return residuals, jacobian * local_values(frame.scale, m, 1.0)[:, None, :]
    return residuals, jacobian * frame.scale


def local_product(jacobian, du, member: Member):
    """``J du`` ``(F S C,)`` of a Jacobian in flight blocks ``(F, S C, K)``."""
    return jnp.einsum("fnk,fk->fn", jacobian, local_values(du, member, 0.0)).ravel()


def _tangent(evaluation: Evaluation, jacobian, du, member: Member):
    """The residuals' tangent ``J du`` (`J` in flight blocks where `evaluation.local`)."""
    return local_product(jacobian, du, member) if evaluation.local else jacobian @ du


@_scaled.defjvp
def _scaled_jvp(evaluation, batched, primals, tangents):
    u, frame = primals
    du, _ = tangents
    residuals, jacobian = _scaled_evaluation(evaluation, batched, u, frame)
    return (residuals, jacobian), (_tangent(evaluation, jacobian, du, frame.member), jnp.zeros_like(jacobian))


class Objective(eqx.Module):
    """``(u, frame) -> (r, (r, dr/du))``: the residuals optimistix minimises, with the
    residuals and Jacobian at u as `aux`. `batched`: only ever called under `vmap`
    over several members (`evaluator`)."""

    evaluation: Evaluation = eqx.field(static=True)
    batched: bool = eqx.field(static=True, default=False)

    def __call__(self, u, frame: Frame):
        residuals, jacobian = _scaled(self.evaluation, self.batched, u, frame)
        return residuals, (residuals, jacobian)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _shaped(evaluation: Evaluation, shapes, u, frame: Frame):
    """Zeros shaped as `_scaled`'s ``(r, dr/du)``, linearised as it is."""
    return _zeros(shapes, u)


def _zeros(shapes, u):
    zero = 0.0 * jnp.sum(u)  # traced from u, as `_scaled`'s outputs are
    return tuple(jnp.broadcast_to(zero, shape) for shape in shapes)


@_shaped.defjvp
def _shaped_jvp(evaluation, shapes, primals, tangents):
    u, frame = primals
    du, _ = tangents
    residuals, jacobian = _zeros(shapes, u)
    return (residuals, jacobian), (_tangent(evaluation, jacobian, du, frame.member), jnp.zeros_like(jacobian))


class ShapedObjective(eqx.Module):
    """`Objective`'s outputs and linearisation (``J du``, one matrix product) without
    its evaluation: zeros of `shapes` ``((m,), J's shape)``.

    A Gauss-Newton solver's ``init`` traces its objective only for the structure of
    its state, whose linearisation's jaxpr its ``step`` then applies to the Jacobian it
    evaluates (optimistix keeps the state's jaxpr); this objective's jaxpr is the same
    (a test compares them), and costs no trace of the integration, which the
    corrections' idle slots traced for nothing but these shapes (1.2 s of the 3.6 s
    of tracing a batch's program on the 2-core machine; a fit's window traces the
    integration anyway, for its step)."""

    evaluation: Evaluation = eqx.field(static=True)
    shapes: tuple = eqx.field(static=True)

    def __call__(self, u, frame: Frame):
        residuals, jacobian = _shaped(self.evaluation, self.shapes, u, frame)
        return residuals, (residuals, jacobian)
