"""`Frozen`: a diffrax solver that fails a flight past its blow-up limit, for the
shared-step integration of many flights as one ODE (`freeflight._evaluate`)."""

from __future__ import annotations

from collections.abc import Callable

import diffrax
import equinox as eqx
import jax.numpy as jnp


class Frozen(diffrax.AbstractAdaptiveSolver):
    """A solver whose step fails a flight (its row of the stacked state) that is past
    its blow-up limit or non-finite at the end of the step: the row becomes ``inf``
    with zero error, so that it never sets the shared step size again.

    Checked once per step, on the step's result (checking each stage's derivatives
    cost half of a 64-flight evaluation's time).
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
