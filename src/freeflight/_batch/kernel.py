"""The compiled kernel of `fit_batch`: residuals and Jacobians of a batch of members.

- The Jacobian of every flight is materialised once per iteration by forward mode
  (one integration carrying the p tangents, the paper's parametric
  differentiation). Tangent j perturbs unknown j of every flight at once; flights
  do not interact, so this yields every flight's own Jacobian.
- Flights with the same stations share one step sequence: their states are stacked
  into one ODE state whose step-size control takes, at each step, the largest
  error of any flight (every flight is integrated at least as finely as it would be
  alone). If one flight's integration fails (a wild trial point), that evaluation
  is redone flight by flight, so the failure stays with that flight.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._model import Model
from .._simulate import FlightArrays, Integrator, blow_up_limit, flight_functions, over_flights, solve_flight

#: Termination: a flight has converged when, for every unknown, the Gauss-Newton
#: correction still to come is below ``RTOL * |theta|`` or moves the residuals by
#: less than ``ATOL`` degrees (in scaled unknowns): the single fit's tolerances
#: (`freeflight._fit.RTOL`/`ATOL`, a few millionths of a standard error). Tighter
#: (1e-8, with a per-flight polish after the shared-step pass, as first built) moved
#: the values by a median 1e-5 (at most 4e-4) standard errors and cost 1.7x the time.
RTOL = 1e-5
ATOL = 1e-5


@dataclasses.dataclass(frozen=True)
class Kernel:
    """What the compiled batch solve is (static: a new kernel is a new compilation).

    - `shared_steps`: integrate the flights of a block with one step sequence
      (requires identical stations); else each flight has its own.
    - `jacobian`: ``"forward"`` (forward-mode sensitivities) or a relative step
      ``h`` for one-sided finite differences (``dtheta = h * |theta|``, or ``h``
      at 0), for the robustness benchmark.
    - `damped`: Levenberg-Marquardt; False is the paper's plain Gauss-Newton (every
      finite full step is taken).
    - `rtol`, `atol`: termination of the solve (`RTOL`, `ATOL`).
    """

    model: Model
    integrator: Integrator
    shared_steps: bool = True
    jacobian: str | float = "forward"
    damped: bool = True
    rtol: float = RTOL
    atol: float = ATOL


class Members(eqx.Module):
    """A batch of independent problems with one layout; leading axis = member.

    `data` holds ``(B, F, ...)`` arrays: F flights per member (1 for `fit_batch`).
    """

    start: jax.Array  # (B, p) starting values of the free unknowns
    fixed: jax.Array  # (B, q) values of the fixed parameters
    data: FlightArrays


class _Frozen(diffrax.AbstractAdaptiveSolver):
    """A solver whose step fails a flight (its row of the stacked state) that is past
    its blow-up limit or non-finite at the end of the step: the row becomes ``inf``
    with zero error, so that it never sets the shared step size again.

    Checked once per step, on the step's result (checking each stage's
    derivatives, as first built, cost half of a 64-flight evaluation's time).
    """

    solver: diffrax.AbstractSolver
    alive: Callable = eqx.field(static=True)  # (n, n_states) -> (n,) bool

    def __init__(self, solver, alive):
        if isinstance(solver, diffrax.AbstractRungeKutta) and solver.scan_kind is None:
            # What diffeqsolve does for forward mode, which it cannot see through us.
            solver = eqx.tree_at(lambda s: s.scan_kind, solver, "lax", is_leaf=lambda x: x is None)
        self.solver, self.alive = solver, alive

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):
        return self.solver.interpolation_cls

    def order(self, terms):
        return self.solver.order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def init(self, terms, t0, t1, y0, args):
        return self.solver.init(terms, t0, t1, y0, args)

    def func(self, terms, t0, y0, args):
        return self.solver.func(terms, t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        y1, error, dense, solver_state, result = self.solver.step(terms, t0, t1, y0, args, solver_state, made_jump)
        ok = self.alive(y1)[:, None]
        return jnp.where(ok, y1, jnp.inf), jnp.where(ok, error, 0.0), dense, solver_state, result


def _solve_shared(model, integrator, coefficients, initial, x, constants, knots, splines):
    """All flights (leading axis n) integrated as one ODE on common stations `x`.

    Step-size control uses the largest per-flight RMS error, so each flight is
    integrated at least as accurately as alone; a flight that blows up (non-finite,
    or past the single fit's `blow_up_limit`) fails alone (`_Frozen`). Returns
    ``(observed (n, S, C), ok)``: observed ``inf`` for a failed flight, `ok` False
    when the integration as a whole failed (step budget).
    """
    def one_rhs(s, y, c, k, kn, sp):
        return flight_functions(model, c, k, kn, sp)[0](s, y)

    # The single fit's blow-up rule (`blow_up_limit`), per flight: a flight past it
    # fails alone instead of dragging every flight's steps to nothing.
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
        _Frozen(integrator.solver, alive),
        t0=0.0,
        t1=x[-1],
        dt0=None,
        y0=initial,
        saveat=diffrax.SaveAt(ts=x),
        stepsize_controller=diffrax.PIDController(rtol=integrator.rtol, atol=integrator.atol, norm=worst_flight),
        adjoint=diffrax.ForwardMode(),
        max_steps=integrator.max_steps,
        throw=False,
    )
    ys = jnp.swapaxes(solution.ys, 0, 1)  # (n, S, n_states)

    def observe(s, y, c, k, kn, sp):
        return flight_functions(model, c, k, kn, sp)[1](s, y)

    per_station = jax.vmap(observe, in_axes=(0, 0, None, None, None, None))
    observed = jax.vmap(per_station, in_axes=(None, 0, 0, 0, 0, 0))(x, ys, coefficients, constants, knots, splines)
    ok = solution.result == diffrax.RESULTS.successful
    flight_ok = ok & alive(ys) & jnp.all(jnp.isfinite(observed), axis=(1, 2))
    return jnp.where(flight_ok[:, None, None], observed, jnp.inf), ok


def _residuals(kernel: Kernel, theta, fixed, slots, data: FlightArrays):
    """``(r (B, m), ok (B,), whole)``: measured - observed of every member (0 where
    not measured); `ok` per member; `whole` False when a shared-step integration
    failed as a whole (its step budget), so that it must be redone flight by flight."""
    model, integrator = kernel.model, kernel.integrator
    full = jnp.concatenate([theta, fixed], axis=1)
    coefficients, initial = full[:, slots[0]], full[:, slots[1]]  # (B, F, .)
    b, f = coefficients.shape[:2]

    def flat(a):
        return a.reshape((b * f,) + a.shape[2:])

    args = (flat(coefficients), flat(initial))
    inputs = (flat(data.constants), flat(data.knots), flat(data.splines))
    if kernel.shared_steps:
        observed, whole = _solve_shared(model, integrator, *args, data.x[0, 0], *inputs)
    else:
        def solve(c, y0, x, k, kn, sp):
            return solve_flight(model, integrator, c, y0, x, k, kn, sp)[1]

        observed, whole = over_flights(solve, args[0], args[1], flat(data.x), *inputs), jnp.asarray(True)
    observed = observed.reshape(data.measured.shape)
    ok = jnp.all(jnp.isfinite(observed), axis=(1, 2, 3))
    r = jnp.where(data.mask > 0, data.measured - observed, 0.0).reshape(b, -1)
    return r, ok, whole


def _evaluate_with(kernel: Kernel, theta, fixed, slots, data):
    """``(r, J = dr/dtheta (B, m, p), ok, whole)`` of every member (see `_residuals`)."""
    p = theta.shape[1]
    if kernel.jacobian == "forward":
        def shifted(d):  # d (p,) moves unknown j of every member: flights are independent
            r, ok, whole = _residuals(kernel, theta + d, fixed, slots, data)
            return r, (r, ok, whole)

        jacobian, (r, ok, whole) = jax.jacfwd(shifted, has_aux=True)(jnp.zeros(p, dtype=theta.dtype))
        return r, jacobian, ok, whole
    step = float(kernel.jacobian) * jnp.where(theta != 0, jnp.abs(theta), 1.0)  # (B, p)
    r, ok, whole = _residuals(kernel, theta, fixed, slots, data)

    def column(j):
        moved = theta + jax.nn.one_hot(j, p, dtype=theta.dtype) * step
        rj, okj, wholej = _residuals(kernel, moved, fixed, slots, data)
        return (rj - r) / jnp.take(step, j, axis=1)[:, None], okj, wholej

    columns, oks, wholes = jax.lax.map(column, jnp.arange(p))
    return r, jnp.moveaxis(columns, 0, -1), ok & jnp.all(oks, axis=0), whole & jnp.all(wholes)


def _evaluate(kernel: Kernel, theta, fixed, slots, data):
    """As `_evaluate_with`. With shared steps, an integration that fails as a whole
    (its step budget) is redone flight by flight, so the failure stays with the
    flight that caused it."""
    if not kernel.shared_steps:
        return _evaluate_with(kernel, theta, fixed, slots, data)[:3]
    shared = _evaluate_with(kernel, theta, fixed, slots, data)
    per_flight = dataclasses.replace(kernel, shared_steps=False)
    return jax.lax.cond(~shared[3], lambda: _evaluate_with(per_flight, theta, fixed, slots, data)[:3],
                        lambda: shared[:3])
