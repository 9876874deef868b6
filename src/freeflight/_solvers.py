"""The optimistix and lineax solvers of the differential corrections, built from
those libraries' parts with the numbers of `freeflight._policy`: Levenberg-Marquardt
with freeflight's trust region, damped Gauss-Newton, and the linear solvers of
their corrections (the dense minimum-norm SVD, `MinimumNorm`; the block-arrow
solve of a joint fit, `Schur`).

Imported only where a program is traced (`freeflight._policy.solver`): a process
that loads its programs stored (a warm ``freeflight fit``) never imports optimistix
or lineax (issue #21).
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from . import _policy as policy
from ._blocks import Blocks, Factor


def _silent(**fields):
    """No iteration log (optimistix's ``verbose``)."""


class TrustRegion(optx.ClassicalTrustRegion):
    """Levenberg-Marquardt's trust region: `optx.ClassicalTrustRegion` that also
    accepts a step whose actual and predicted changes of the sum of squares are both
    below `negligible` of it (MINPACK's ``ftol`` test). Its fields and why:
    `freeflight._policy.TRUST_REGION`."""

    negligible: float = policy.NEGLIGIBLE_STEP

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, new_state = super().step(first_step, y, y_eval, f_info, f_eval_info, state)
        f = f_info.as_min()
        predicted = self.predict_reduction(jax.tree.map(jnp.subtract, y_eval, y), f_info)
        negligible = (jnp.abs(f_eval_info.as_min() - f) <= self.negligible * f) & (-predicted <= self.negligible * f)
        return step_size, accept | negligible, result, new_state


_svd = policy.per_member(lambda matrix: tuple(jnp.linalg.svd(matrix, full_matrices=False)))


class _Structure(eqx.Module):
    """The unknowns' structure, carried static through a solver state."""

    value: object = eqx.field(static=True)


class Undifferentiated(lx.AbstractLinearSolver):
    """What the least-squares solvers here share: never differentiated (the
    corrections' Jacobian is an output, not a function), real, and of any rank."""

    def transpose(self, state, options):
        raise NotImplementedError(f"{type(self).__name__} is not differentiated")

    def conj(self, state, options):
        return state, {}

    def assume_full_rank(self):
        return False


class MinimumNorm(Undifferentiated):
    """The minimum-norm least-squares solution by SVD (as `lx.SVD`, with its cutoff),
    one SVD per member under `vmap` (`freeflight._policy.per_member`): the linear solver of every
    optimistix solver here. It leaves an unknown with a zero Jacobian column (an
    inert padding unknown) where it is."""

    def init(self, operator, options):
        return _svd(operator.as_matrix()), _Structure(operator.in_structure())

    def compute(self, state, vector, options):
        (u, s, vt), structure = state
        flat = jnp.concatenate([jnp.ravel(leaf) for leaf in jax.tree.leaves(vector)])
        mask = s > jnp.finfo(s.dtype).eps * max(u.shape[0], vt.shape[1]) * s[0]
        inverse = jnp.where(mask, 1.0 / jnp.where(mask, s, 1.0), 0.0)
        solution = vt.T @ (inverse * (u.T @ flat))
        leaves, treedef = jax.tree.flatten(structure.value)
        parts = jnp.split(solution, np.cumsum([leaf.size for leaf in leaves])[:-1])
        value = jax.tree.unflatten(treedef, [p.reshape(leaf.shape) for p, leaf in zip(parts, leaves)])
        return value, lx.RESULTS.successful, {"rank": jnp.sum(mask)}


class DampedGaussNewton(optx.AbstractGaussNewton):
    """Gauss-Newton corrections with a backtracking (Armijo) line search.

    The paper's full Gauss-Newton step is tried first at every iteration; if it does
    not reduce the sum of squares enough, or its integration fails, it is halved
    until it does. Assembled from optimistix parts: `NewtonDescent` (by SVD, `MinimumNorm`, so that
    an unknown with a zero Jacobian column stays where it is) + `BacktrackingArmijo`.
    """

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.NewtonDescent = optx.NewtonDescent(linear_solver=MinimumNorm())
    search: optx.BacktrackingArmijo = optx.BacktrackingArmijo(decrease_factor=0.5, slope=0.1)
    verbose: Callable = _silent


class Schur(Undifferentiated):
    """The least-squares solution of a joint fit's (damped) linearisation by blocks,
    for optimistix's descents: Levenberg-Marquardt's operator ``d -> (J d, sqrt(lambda)
    d)`` or Gauss-Newton's ``d -> J d``. The blocks are read by ``ps + k`` products of
    the operator (`Blocks.probes`) and the damping from the second part of one of
    them; no ``(F n, p)`` matrix is formed or factored."""

    blocks: Blocks = eqx.field(static=True)

    def init(self, operator, options):
        del options
        probes = jnp.asarray(self.blocks.probes(), dtype=jnp.float64)
        out = jax.vmap(operator.mv)(probes)
        if isinstance(out, tuple):  # (J d, sqrt(lambda) d)
            columns, damped = out
            root = jnp.sum(damped[0] * probes[0]) / jnp.sum(probes[0] ** 2)
        else:
            columns, root = out, jnp.zeros((), probes.dtype)
        js, jo = self.blocks.from_probes(columns)
        return js, jo, root, Factor.of(js, jo, root**2)

    def compute(self, state, vector, options):
        del options
        js, jo, root, factor = state
        residuals, damped = vector if isinstance(vector, tuple) else (vector, None)
        gs, go = self.blocks.gradient(js, jo, residuals)
        if damped is not None:
            vs, vo = self.blocks.gather(damped)
            gs, go = gs + root * vs, go + root * vo
        ds, do = factor.solve(gs, go)
        return self.blocks.scatter(ds, do), lx.RESULTS.successful, {}


def build(name: str, blocks: Blocks | None = None) -> optx.AbstractLeastSquaresSolver:
    """`freeflight._policy.solver`: the optimistix solver called `name`, with the
    policy's tolerances and trust region.

    Scalar array fields (optimistix's `LearningRate` holds one) are plain floats
    here: a program closing over a JAX array was dispatched, from its second call
    on, without that constant among its arguments (jax 0.10.2: "Execution supplied
    51 arguments but compiled program expected 55").

    `blocks` (`freeflight._blocks.Blocks`): the linear solves go by the block-arrow
    structure of a joint fit (`Schur`) instead of the dense SVD (`MinimumNorm`)."""
    with jax.ensure_compile_time_eval():  # concrete even when first asked for inside a trace
        linear = MinimumNorm() if blocks is None else Schur(blocks)
        tolerances = {"rtol": policy.RTOL, "atol": policy.ATOL}
        if name == "levenberg-marquardt":
            chosen = eqx.tree_at(lambda s: s.search, optx.LevenbergMarquardt(**tolerances, linear_solver=linear),
                                 TrustRegion(**policy.TRUST_REGION))
        elif name == "damped-gauss-newton":
            chosen = DampedGaussNewton(**tolerances, descent=optx.NewtonDescent(linear_solver=linear))
        elif name == "gauss-newton":
            chosen = optx.GaussNewton(**tolerances, linear_solver=linear)
        else:
            raise ValueError(f"unknown solver {name!r}; use one of {', '.join(policy.SOLVERS)}")
        return concrete(chosen)


def concrete(chosen: optx.AbstractLeastSquaresSolver) -> optx.AbstractLeastSquaresSolver:
    """`chosen` with its scalar array fields as floats (see `build`), hashable."""
    with jax.ensure_compile_time_eval():
        return jax.tree.map(lambda leaf: float(leaf) if eqx.is_array(leaf) and leaf.ndim == 0 else leaf, chosen)
