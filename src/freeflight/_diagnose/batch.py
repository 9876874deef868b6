"""Independent refits run together: one vmapped, compiled solve per group of equal shape.

The candidates of a search round are independent least-squares problems. Those that
share a model object and array shapes are stacked into one `Arrays` pytree and solved
by `eqx.filter_vmap` of the fitter's own compiled solve, `freeflight._fit.run_solver`,
with a silent solver: the flight-specific candidates of different flights, and every
built-in candidate (they all run on the extended model, see `variants.extended`).

Compilation, not arithmetic, dominates the cost of a diagnosis (a new shape costs
seconds, a refit milliseconds), so shapes are kept few:

- batches have a fixed size `BATCH` (a short group is padded by repeating its last
  member, whose copy is discarded);
- the unknowns are padded with inert ones to a multiple of `UNKNOWNS_STEP`, at least
  the width the caller asks for: they enter no residual, so their Jacobian columns
  are zero, the Newton step (solved by SVD, minimum norm) leaves them at 0, and they
  are dropped from the result. The search asks for room for two more unknowns than
  the base fit has, so the base fit (p unknowns) and its candidates (p + 1, p + 2)
  share one compile, and so do problems of similar size;
- the fixed values are zero-padded to the largest count a layout of that model and
  flight count can have (the slots never point at the padding).

A member that does not converge with damped Gauss-Newton is solved again by
Levenberg-Marquardt (batched the same way), as `fit` does for a single problem.
Results are assembled by the fitter's own `make_result`, so they read like any fit.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .._errors import FreeflightError
from .._fit import ATOL, RTOL, DampedGaussNewton, Objective, run_solver
from .._result import FitResult, make_result

#: Members per compiled batch (short groups are padded to this size).
BATCH = 4
#: The unknowns of a compiled solve are padded to a multiple of this.
UNKNOWNS_STEP = 4
#: Solver steps allowed per refit, as `fit`'s default.
MAX_STEPS = 100


@dataclasses.dataclass(frozen=True, eq=False)
class Job:
    """One refit: `problem` from `start` (its free values). `stand_in`, if given, is a
    problem with the same free unknowns, residuals and fixed values that is solved in
    its place (the extended model standing in for the given one, to share a compile);
    the result is reported for `problem`."""

    problem: object
    start: np.ndarray
    stand_in: object | None = None
    label: str = ""
    width: int = 0  # pad the unknowns to at least this many


@dataclasses.dataclass(frozen=True, eq=False)
class Refit:
    """A finished refit: the result, and the residual vector and its Jacobian with
    respect to the free unknowns at the solution (for held-out validation), or the
    reason it failed (``result is None``)."""

    result: FitResult | None
    residuals: np.ndarray | None = None
    jacobian: np.ndarray | None = None
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.result is not None and self.result.converged


def _solver(name):
    if name == "auto":
        # SVD, not the default QR: the padded unknowns have zero Jacobian columns.
        descent = optx.NewtonDescent(linear_solver=lx.AutoLinearSolver(well_posed=False))
        return DampedGaussNewton(rtol=RTOL, atol=ATOL, descent=descent)
    return optx.LevenbergMarquardt(rtol=RTOL, atol=ATOL)


@eqx.filter_jit
def _solve_batch(objective, solver, arrays, max_steps):
    return eqx.filter_vmap(lambda member: run_solver(objective, solver, member, max_steps))(arrays)


def padded_size(n: int, at_least: int = 0) -> int:
    """How many unknowns a compiled solve of `n` unknowns carries: the multiple of
    `UNKNOWNS_STEP` at or above both `n` and `at_least`."""
    return max(UNKNOWNS_STEP, -(-max(n, at_least) // UNKNOWNS_STEP) * UNKNOWNS_STEP)


def _padded_arrays(problem, start, at_least=0):
    """The problem's arrays at `start`, unknowns padded to `padded_size` and fixed
    values to a model-wide size (slots renumbered to match)."""
    arrays = problem.arrays(start, np.ones_like(start))
    p = start.shape[0]
    extra = padded_size(p, at_least) - p
    model, n_flights = problem.model, len(problem.flights)
    width = (len(model.coefficients) + len(model.states)) * n_flights
    fixed = jnp.zeros(width).at[: arrays.fixed.shape[0]].set(arrays.fixed)
    shift = lambda slots: jnp.where(slots >= p, slots + extra, slots)  # noqa: E731  fixed values move up
    return eqx.tree_at(
        lambda a: (a.start, a.scale, a.fixed, a.coefficient_slots, a.initial_slots),
        arrays,
        (jnp.concatenate([arrays.start, jnp.zeros(extra)]), jnp.ones(p + extra), fixed,
         shift(arrays.coefficient_slots), shift(arrays.initial_slots)),
    )


def _shape_key(job):
    solved = job.stand_in or job.problem
    leaves = jax.tree_util.tree_leaves(solved.data)
    shapes = tuple(np.shape(leaf) for leaf in leaves)
    return solved.model, solved.integrator, padded_size(len(job.start), job.width), shapes


def refit_many(jobs, *, progress=None, solvers=("auto", "levenberg-marquardt")) -> list[Refit]:
    """Solve every `Job`; the `Refit`s in the same order.

    The first of `solvers` solves every job; each further one retries the jobs not
    yet converged (keeping the first attempt, with a note, if the retry does not
    converge either). Never raises for one job's sake: a job that cannot be solved
    gives a `Refit` with ``result=None`` and the reason. `progress(label)` is called
    on the host as each job finishes.
    """
    refits: list[Refit | None] = [None] * len(jobs)
    groups: dict = {}
    for index, job in enumerate(jobs):
        groups.setdefault(_shape_key(job), []).append(index)
    for indices in groups.values():
        _solve_group(jobs, indices, refits, solvers[0])
        for solver_name in solvers[1:]:
            retry = [i for i in indices if _retry(refits[i])]
            first = {i: refits[i] for i in retry}
            _solve_group(jobs, retry, refits, solver_name)
            for i in retry:
                second = refits[i]
                if not second.ok:
                    why = second.error or second.result.status
                    refits[i] = dataclasses.replace(first[i], error=f"not converged; {solver_name} retry: {why}")
        if progress is not None:
            for i in indices:
                progress(jobs[i].label)
    return refits


def _retry(refit: Refit) -> bool:
    """Worth a Levenberg-Marquardt retry: it ran but did not converge."""
    return refit.result is not None and not refit.result.converged


def _solve_group(jobs, indices, refits, solver_name):
    for offset in range(0, len(indices), BATCH):
        chunk = indices[offset: offset + BATCH]
        for i, refit in zip(chunk, _run_chunk([jobs[i] for i in chunk], solver_name)):
            refits[i] = refit


def _run_chunk(chunk, solver_name) -> list[Refit]:
    label = "damped-gauss-newton" if solver_name == "auto" else solver_name
    try:
        members = [_padded_arrays(job.stand_in or job.problem, np.asarray(job.start, dtype=float), job.width)
                   for job in chunk]
        members += [members[-1]] * (BATCH - len(members))
        stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *members)
        solved = chunk[0].stand_in or chunk[0].problem
        objective = Objective(solved.model, solved.integrator)
        outputs = _solve_batch(objective, _solver(solver_name), stacked, MAX_STEPS)
        theta, _, code, steps, start_ok, residuals, jacobian = (np.asarray(o) for o in outputs[:7])
    except (FreeflightError, ArithmeticError, ValueError, RuntimeError) as error:
        return [Refit(None, error=f"solve failed: {error}") for _ in chunk]
    refits = []
    for k, job in enumerate(chunk):
        p = len(job.start)
        if not start_ok[k]:
            refits.append(Refit(None, error="the starting values do not integrate"))
            continue
        refits.append(_assemble(job.problem, np.asarray(job.start, dtype=float), theta[k, :p], residuals[k],
                                jacobian[k, :, :p], int(code[k]), int(steps[k]), label))
    return refits


def _assemble(problem, start, theta, residuals, jacobian, code, steps, label) -> Refit:
    finite = np.all(np.isfinite(theta)) and np.all(np.isfinite(residuals)) and np.all(np.isfinite(jacobian))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # identifiability messages stay in result.warnings
            result = make_result(problem, theta, residuals, jacobian, code=code, solver=label, records=(),
                                 notes=[], best=start)
    except (FreeflightError, ArithmeticError, ValueError, AssertionError, np.linalg.LinAlgError) as error:
        return Refit(None, error=f"the result could not be assembled: {error}")
    result = dataclasses.replace(result, iterations=steps)
    if not finite:  # make_result fell back to the start; the Jacobian held here is not its own
        return Refit(result, error="the final point did not integrate")
    return Refit(result, np.asarray(residuals), np.asarray(jacobian))
