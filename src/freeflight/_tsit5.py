"""`UnrolledTsit5`: diffrax's Tsit5 with its seven stages written out.

diffrax evaluates the stages of a Runge-Kutta step in a loop over stages (one
`lax.while_loop` iteration per stage, the stage increments kept in a buffer), which
lets one implementation serve every explicit, implicit and IMEX tableau. For the
small states of flight dynamics on a CPU that inner loop, not arithmetic, is most
of a step's cost. Written out, the stages of an explicit tableau are one straight
block of array operations that XLA fuses: the same arithmetic in the same order,
the same results to rounding, and (measured on 64 Eq. 2 flights with 6 tangents)
1.7x faster with shared steps, 2.4x faster flight by flight.

Everything else is diffrax's: tableau, error estimate, 5th-order dense output
(Tsit5's interpolation), and the integration loop, step-size control and saving of
`diffrax.diffeqsolve`, in which this solver is used as any other.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np


def _combine(y, weights, increments):
    """``y + sum_j w_j k_j`` (or the sum alone when `y` is None), zero weights skipped."""
    terms = [float(w) * k for w, k in zip(weights, increments) if w != 0]
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return total if y is None else y + total


class UnrolledTsit5(diffrax.Tsit5):
    """Tsitouras' 5(4) pair, as `diffrax.Tsit5`, with the stages unrolled.

    For ordinary differential equations (`diffrax.ODETerm`). The solver state is the
    vector field at the start of the step (first same as last: the seventh stage
    is evaluated at the new point and reused by the next step), computed once by
    `init`. Results agree with `diffrax.Tsit5` to rounding (tested).
    """

    def init(self, terms, t0, t1, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tableau = self.tableau
        f0 = solver_state
        if made_jump is not False:  # a jump at t0: the stored derivative is stale
            f0 = jax.lax.cond(made_jump, lambda: terms.vf(t0, y0, args), lambda: f0)
        dt = t1 - t0
        increments = [terms.prod(f0, dt)]
        for a, c in zip(tableau.a_lower, tableau.c):
            y = jtu.tree_map(lambda y, *k: _combine(y, a, k), y0, *increments)
            f = terms.vf(t0 + float(c) * dt, y, args)
            increments.append(terms.prod(f, dt))
        y1 = y  # the last stage's point is the solution (first same as last)
        error = jtu.tree_map(lambda *k: _combine(None, tableau.b_error, k), *increments)
        dense = dict(y0=y0, y1=y1, k=jtu.tree_map(lambda *k: jnp.stack(k), *increments))
        return y1, error, dense, f, diffrax.RESULTS.successful


# The unrolled step relies on Tsit5's tableau being first-same-as-last: the last
# stage is evaluated at t1 on the solution's weights.
assert float(UnrolledTsit5.tableau.c[-1]) == 1.0
assert np.allclose(UnrolledTsit5.tableau.a_lower[-1], UnrolledTsit5.tableau.b_sol[:-1])
