"""Residuals and their forward-mode Jacobian for members of a fit: the paper's
parametric differentiation, for one problem or many at once.

A *member* is one least-squares problem: one or several flights, the unknowns
``theta`` they share or own, and fixed values; `Member` holds its arrays. For every
flight, forward mode through the integrator differentiates the observed channels
with respect to that flight's own coefficients and initial conditions (a few
tangents, not one per unknown of the whole fit); the blocks are then placed in the
columns of the unknowns they came from::

    r(theta) = (measured - observed(theta)) / sigma   (every flight, station, channel; 0 where not measured)
    J(theta) = dr / dtheta

The function optimistix sees, these residuals in scaled unknowns, is
`freeflight._objective.Objective`.

Evaluated for one member, the flights are integrated one by one (a single flight
without `vmap`: a vmapped integration loop costs 2.5x even for one member). When
the corrections run many members side by side (`jax.vmap` over members), the
batched evaluation integrates every flight of every member at once; with
``shared_steps`` (flights at identical stations) as *one* ODE whose step-size
control takes the largest error of any flight, so every flight is integrated at
least as finely as alone and the batch shares one step sequence (measured: 205-280
us per flight against 570-640 us vmapped). The batched rule is a
`jax.custom_batching.custom_vmap`, so the solver code is the same for one member and
for many.

A failed integration never produces numbers: its residuals are ``inf``, which the
corrections treat as a rejected step.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from ._model import Model
from ._simulate import FlightArrays, Integrator, blow_up_limit, controller, flight_functions, over_flights, solve_flight
from ._cache import quiet_checks, quiet_jit


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Member:
    """One least-squares problem as arrays (a leading axis when stacked: `Members`).

    - `candidates` ``(K, p)``: start candidates of the free unknowns; rows past
      `count` repeat the last and are never evaluated;
    - `count` ``()``: how many candidates are real (>= 1);
    - `fixed` ``(q,)``: values of the fixed parameters;
    - `coefficient_slots` ``(F, n_coef)``, `initial_slots` ``(F, n_states)``:
      indices into ``concat(theta, fixed)`` of every flight's coefficients and
      initial states (`Layout`);
    - `data`: the member's F flights (`FlightArrays`).
    """

    candidates: jax.Array
    count: jax.Array
    fixed: jax.Array
    coefficient_slots: jax.Array
    initial_slots: jax.Array
    data: FlightArrays


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """How members are evaluated (static: a new one is a new compilation).

    - `model`, `integrator`: the equations and their integration.
    - `shared_steps`: when members are evaluated side by side, integrate all their
      flights as one ODE (requires identical stations for every flight).
    - `jacobian`: ``"forward"`` (forward-mode sensitivities) or a relative step
      ``h`` for one-sided finite differences (``dtheta = h |theta|``, ``h`` at 0),
      the approach the paper abandoned, for the robustness benchmark.
    - `local`: the Jacobian stays in flight blocks ``(F, S C, K)``, each flight's
      rows against its own K local unknowns (their columns: the member's slots), never
      placed in the ``(F S C, p)`` matrix (joint fits of many flights: `freeflight._blocks`).
    """

    model: Model
    integrator: Integrator
    shared_steps: bool = False
    jacobian: str | float = "forward"
    local: bool = False


# -- flights ----------------------------------------------------------------------------


def _solve_shared(model, integrator, coefficients, initial, x, constants, knots, splines, breaks, tolerance):
    """All flights (leading axis n) integrated as one ODE on common stations `x`.

    Step-size control uses the largest per-flight RMS error, so each flight is
    integrated at least as accurately as alone; a flight that blows up (non-finite,
    or past `blow_up_limit`) fails alone (`freeflight._frozen.Frozen`). Returns ``(observed (n, S, C),
    whole)``: observed ``inf`` for a failed flight, `whole` False when the
    integration as a whole failed (its step budget).
    """
    import diffrax  # where the program is traced (`freeflight._simulate`)

    from ._frozen import Frozen

    def one_rhs(s, y, c, k, kn, sp):
        return flight_functions(model, c, k, kn, sp)[0](s, y)

    initial = jax.vmap(model.initial_state)(initial, coefficients, constants)
    bounded, limits = blow_up_limit(model, integrator, initial)

    def alive(ys):  # (n, ..., n_states) -> (n,)
        size = jnp.where(bounded, jnp.abs(ys), 0.0).reshape(ys.shape[0], -1)
        return jnp.all(jnp.isfinite(ys).reshape(ys.shape[0], -1), axis=1) & (jnp.max(size, axis=1) < limits)

    def rhs(s, ys, args):
        return jax.vmap(one_rhs, in_axes=(None, 0, 0, 0, 0, 0))(s, ys, coefficients, constants, knots, splines)

    def worst_flight(error):  # error: (n, n_states), already scaled by atol + rtol |y|
        error = jnp.where(jnp.isfinite(error), error, 0.0)
        return jnp.max(jnp.sqrt(jnp.mean(error**2, axis=1)))

    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        Frozen(integrator.stepper, alive),
        t0=0.0,
        t1=x[-1],
        dt0=None,
        y0=initial,
        saveat=diffrax.SaveAt(ts=x),
        stepsize_controller=controller(jnp.min(tolerance, axis=0), jnp.sort(breaks.ravel()), norm=worst_flight),
        adjoint=diffrax.ForwardMode(),
        max_steps=integrator.max_steps,
        throw=False,
    )
    ys = jnp.swapaxes(solution.ys, 0, 1)  # (n, S, n_states)

    def observe(s, y, c, k, kn, sp):
        return flight_functions(model, c, k, kn, sp)[1](s, y)

    per_station = jax.vmap(observe, in_axes=(0, 0, None, None, None, None))
    observed = jax.vmap(per_station, in_axes=(None, 0, 0, 0, 0, 0))(x, ys, coefficients, constants, knots, splines)
    whole = solution.result == diffrax.RESULTS.successful
    flight_ok = whole & alive(ys) & jnp.all(jnp.isfinite(observed), axis=(1, 2))
    return jnp.where(flight_ok[:, None, None], observed, jnp.inf), whole


def nearest(model: Model, observed, measured):
    """`observed` ``(..., C)`` with each of the model's periodic channels
    (`Model.periodic`) shifted by whole periods to the value nearest `measured`: a
    roll angle read modulo 360 deg is compared with the integrated one that many
    turns on. The shift is a constant of the unknowns (no derivative); a value that
    is not finite is left as it is."""
    if not model.periodic:
        return observed
    period = jnp.asarray([model.periodic.get(c, 0.0) for c in model.channel_names])
    cyclic = period > 0
    gap = (measured - observed) / jnp.where(cyclic, period, 1.0)
    turns = jnp.where(cyclic & jnp.isfinite(gap), jnp.round(gap), 0.0)
    return observed + jax.lax.stop_gradient(turns) * period


def _observed(evaluation: Evaluation, local, data: FlightArrays, shared: bool):
    """``(observed (n, S, C), whole)`` of n flights at their local unknowns ``(n, K)``
    (coefficients then initial states), periodic channels `nearest` the data."""
    model, integrator = evaluation.model, evaluation.integrator
    n_coef = len(model.coefficients)
    coefficients, initial = local[:, :n_coef], local[:, n_coef:]
    if shared:
        observed, whole = _solve_shared(model, integrator, coefficients, initial, data.x[0], data.constants,
                                        data.knots, data.splines, data.breaks, data.tolerance)
        return nearest(model, observed, data.measured), whole

    def one(c, y0, x, k, kn, sp, br, tol):
        return solve_flight(model, integrator, c, y0, x, k, kn, sp, br, tol)[1]

    observed = over_flights(one, coefficients, initial, data.x, data.constants, data.knots, data.splines,
                            data.breaks, data.tolerance)
    return nearest(model, observed, data.measured), jnp.asarray(True)


def _flight_jacobians(evaluation: Evaluation, local, data: FlightArrays, shared: bool):
    """``(observed (n, S, C), d observed / d local (n, S, C, K), whole)`` of n flights.

    Forward mode: tangent j perturbs local unknown j of every flight at once; flights
    do not interact (with shared steps they share only the step sequence), so this
    gives every flight's own Jacobian with K tangents in all.
    """
    k = local.shape[1]
    if evaluation.jacobian == "forward" and not shared:
        # Each flight differentiated alone (vmap of jacfwd over its own few tangents).
        model, integrator = evaluation.model, evaluation.integrator
        n_coef = len(model.coefficients)

        def one(v, x, constants, knots, splines, breaks, tolerance, measured):
            def observed(v):
                out = solve_flight(model, integrator, v[:n_coef], v[n_coef:], x, constants, knots, splines, breaks,
                                   tolerance)[1]
                out = nearest(model, out, measured)
                return out, out

            return jax.jacfwd(observed, has_aux=True)(v)

        jacobian, observed = over_flights(one, local, data.x, data.constants, data.knots, data.splines, data.breaks,
                                          data.tolerance, data.measured)
        return observed, jacobian, jnp.asarray(True)
    if evaluation.jacobian == "forward":
        def shifted(d):
            observed, whole = _observed(evaluation, local + d, data, shared)
            return observed, (observed, whole)

        jacobian, (observed, whole) = jax.jacfwd(shifted, has_aux=True)(jnp.zeros(k, local.dtype))
        return observed, jacobian, whole
    step = float(evaluation.jacobian) * jnp.where(local != 0, jnp.abs(local), 1.0)  # (n, K)
    observed, whole = _observed(evaluation, local, data, shared)

    def column(j):
        moved, whole_j = _observed(evaluation, local + jax.nn.one_hot(j, k, dtype=local.dtype) * step, data, shared)
        return (moved - observed) / step[:, j, None, None], whole_j

    columns, wholes = jax.lax.map(column, jnp.arange(k))
    return observed, jnp.moveaxis(columns, 0, -1), whole & jnp.all(wholes)


def _flights(evaluation: Evaluation, local, data: FlightArrays):
    """`_flight_jacobians`; with shared steps, an integration that fails as a whole
    (its step budget) is redone flight by flight, so that the failure stays with the
    flight that caused it."""
    if not evaluation.shared_steps:
        return _flight_jacobians(evaluation, local, data, False)[:2]
    shared = _flight_jacobians(evaluation, local, data, True)
    return jax.lax.cond(shared[2], lambda: shared[:2], lambda: _flight_jacobians(evaluation, local, data, False)[:2])


# -- members -----------------------------------------------------------------------------


def _local(theta, fixed, coefficient_slots, initial_slots):
    """Every flight's local unknowns ``(F, K)`` and their slots ``(F, K)``."""
    full = jnp.concatenate([theta, fixed])
    slots = jnp.concatenate([coefficient_slots, initial_slots], axis=1)
    return full[slots], slots


def _placed(theta, slots, data: FlightArrays, observed, local_jacobian, local: bool = False):
    """``(r (m,), J (m, p))`` of one member from its flights' observations and local
    Jacobians: column p collects every local derivative whose slot is p (slots >= p
    index fixed values and fall outside). With `local`, J stays in its flight blocks
    ``(F, S C, K)`` (0 in the columns of fixed values)."""
    measured = data.mask > 0
    residuals = jnp.where(measured, (data.measured - observed) * data.weight, 0.0).ravel()
    local_jacobian = jnp.where(measured[..., None], -local_jacobian * data.weight[..., None], 0.0)
    if local:
        blocks = jnp.where(slots[:, None, None, :] < theta.shape[0], local_jacobian, 0.0)
        return residuals, blocks.reshape(blocks.shape[0], -1, blocks.shape[-1])
    placement = (slots[:, :, None] == jnp.arange(theta.shape[0])).astype(theta.dtype)  # (F, K, p)
    jacobian = jnp.einsum("fsck,fkp->fscp", local_jacobian, placement).reshape(residuals.shape[0], -1)
    return residuals, jacobian


@quiet_checks
@functools.partial(jax.jit, static_argnums=0)
def _members(evaluation: Evaluation, theta, fixed, coefficient_slots, initial_slots, data):
    """``(r (B, m), J (B, m, p))`` of B members at once: every flight of every member
    integrated as one batch of flights (with shared steps if `evaluation` says so).
    Jitted, so that every trace of the corrections' program at these shapes (optimistix's
    `init` traces the objective for its shapes, its `step` for the values) reuses one
    trace of the forward-mode integration (~0.7 s for four flights)."""
    local, slots = jax.vmap(_local)(theta, fixed, coefficient_slots, initial_slots)  # (B, F, K)
    b, f = local.shape[:2]
    flat = jax.tree.map(lambda a: a.reshape((b * f,) + a.shape[2:]), (local, data))
    observed, local_jacobian = _flights(evaluation, *flat)
    observed = observed.reshape((b, f) + observed.shape[1:])
    local_jacobian = local_jacobian.reshape((b, f) + local_jacobian.shape[1:])
    return jax.vmap(functools.partial(_placed, local=evaluation.local))(theta, slots, data, observed, local_jacobian)


@functools.lru_cache(maxsize=None)
def evaluator(evaluation: Evaluation, batched: bool = False):
    """``f(theta, fixed, coefficient_slots, initial_slots, data) -> (r, J)`` of one
    member (`J` with respect to theta), with a `custom_vmap` rule that evaluates a
    batch of members as one batch of flights (`_members`; one member is a batch of
    one, so that both share a trace).

    `batched`: for callers that always `vmap` it over several members (the
    corrections of many slots). JAX traces a `custom_vmap`'s own function at every
    call, also under `vmap` where only the rule runs; this one's is then a
    placeholder of NaNs (`_placeholder`) that traces nothing, so a program of many
    slots traces the integration once, for the slots, not also for one member
    (measured on the 2-core machine: 1.2 s of the 3.6 s of tracing a batch's
    program). Called without `vmap`, it gives NaNs, never numbers. (For one slot the
    function and the rule trace the same batch of one, and the placeholder made
    that trace 0.4 s slower in the rule.)"""

    def one(*member):
        if batched:
            return _placeholder(evaluation, *member)
        return jax.tree.map(lambda a: a[0], _members(evaluation, *(jax.tree.map(lambda a: a[None], member))))

    evaluate = custom_vmap(one)

    @evaluate.def_vmap
    def _batched(axis_size, in_batched, *member):
        def batched(value, is_batched):
            return value if is_batched else jnp.broadcast_to(value, (axis_size,) + value.shape)

        return _members(evaluation, *jax.tree.map(batched, member, tuple(in_batched))), (True, True)

    return evaluate


def output_shapes(evaluation: Evaluation, mask_shape, p: int) -> tuple:
    """The shapes of one member's ``(r, J)`` for data of mask shape ``(F, S, C)`` and
    p free unknowns (`_placed`): ``(F S C,)``, and ``(F S C, p)`` or, where
    `evaluation.local`, in flight blocks ``(F, S C, K)`` (K: the model's parameters)."""
    f, s, c = mask_shape
    jacobian = (f, s * c, len(evaluation.model.parameters)) if evaluation.local else (f * s * c, p)
    return (f * s * c,), jacobian


def _placeholder(evaluation: Evaluation, theta, fixed, coefficient_slots, initial_slots, data: FlightArrays):
    """NaNs shaped as one member's ``(r, J)`` (`output_shapes`)."""
    return tuple(jnp.full(shape, jnp.nan, theta.dtype)
                 for shape in output_shapes(evaluation, data.mask.shape, theta.shape[0]))


def local_values(vector, member: Member, fill):
    """``(F, K)``: `vector` ``(p,)`` (of the free unknowns) at every flight's local
    slots, `fill` at the slots of fixed values."""
    slots = jnp.concatenate([member.coefficient_slots, member.initial_slots], axis=1)
    p = vector.shape[0]
    return jnp.where(slots < p, vector[jnp.minimum(slots, p - 1)], fill)



@quiet_jit
def residuals_and_jacobian(evaluation: Evaluation, theta, member: Member):
    """``(r, dr/dtheta)`` of one member at theta (compiled once per shape)."""
    return evaluator(evaluation)(theta, member.fixed, member.coefficient_slots, member.initial_slots, member.data)


@quiet_jit
def observed(evaluation: Evaluation, theta, member: Member):
    """Observed channels ``(F, S, C)`` of one member at theta (``inf`` for a flight
    whose integration failed): one integration, no tangents."""
    local, _ = _local(theta, member.fixed, member.coefficient_slots, member.initial_slots)
    return _observed(evaluation, local, member.data, False)[0]
