"""Independent refits run together: every candidate of a search round a member of one
queue through the differential corrections (`freeflight._corrections`).

The candidates of a search round are independent least-squares problems. Those that
share a model object and array shapes queue through one compiled program with
`SLOTS` slots; every built-in candidate runs on the extended model (see
`variants.extended`), so they all share one program whatever they free.

Compilation, not arithmetic, dominates the cost of a diagnosis (a new shape costs
seconds, a refit milliseconds), so shapes are kept few:

- the unknowns are padded with inert ones to a multiple of `UNKNOWNS_STEP`, at least
  the width the caller asks for: they enter no residual, so their Jacobian columns
  are zero, the corrections leave them at 0, and they are dropped from the result.
  The search asks for room for two more unknowns than the base fit has, so the
  candidates of a round (p + 1, p + 2) share one program, and so do problems of
  similar size;
- the fixed values are zero-padded to the largest count a layout of that model and
  flight count can have (the slots never point at the padding).

The solvers are `fit`'s (`policy.attempts("auto")`), and results are assembled by the
fitter's own `make_result`, so they read like any fit.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import numpy as np

from .. import _corrections
from .. import _policy as policy
from .._errors import FreeflightError
from .._result import FitResult, make_result

#: Slots of the compiled refits (members solved side by side).
SLOTS = 4
#: Members handed to one call of the program.
WINDOW = 8
#: The unknowns of a compiled solve are padded to a multiple of this.
UNKNOWNS_STEP = 4
#: Back-compatible name: refits solved side by side.
BATCH = SLOTS


@dataclasses.dataclass(frozen=True, eq=False)
class Job:
    """One refit: `problem` from `start` (its free values)."""

    problem: object
    start: np.ndarray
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


def padded_size(n: int, at_least: int = 0) -> int:
    """How many unknowns a compiled solve of `n` unknowns carries: the multiple of
    `UNKNOWNS_STEP` at or above both `n` and `at_least`."""
    return max(UNKNOWNS_STEP, -(-max(n, at_least) // UNKNOWNS_STEP) * UNKNOWNS_STEP)


def _padded_member(problem, start, at_least=0):
    """The problem as a member from `start`, unknowns padded to `padded_size` and
    fixed values to a model-wide size (slots renumbered to match)."""
    start = np.asarray(start, dtype=float)
    p = start.shape[0]
    extra = padded_size(p, at_least) - p
    member = problem.member(np.concatenate([start, np.zeros(extra)]))
    model, n_flights = problem.model, len(problem.flights)
    width = len(model.parameters) * n_flights
    fixed = np.zeros(width)
    fixed[: member.fixed.shape[0]] = member.fixed

    def shift(slots):  # fixed values move up behind the padding
        return np.where(slots >= p, slots + extra, slots)

    return dataclasses.replace(member, fixed=fixed, coefficient_slots=shift(member.coefficient_slots),
                               initial_slots=shift(member.initial_slots))


def _shape_key(job):
    solved = job.problem
    shapes = tuple(np.shape(leaf) for leaf in jax.tree.leaves(solved.data))
    return solved.model, solved.integrator, padded_size(len(job.start), job.width), shapes


def refit_many(jobs, *, progress=None, solvers=policy.AUTO) -> list[Refit]:
    """Solve every `Job`; the `Refit`s in the same order.

    The first of `solvers` solves every job; each further one retries the jobs not
    yet converged from the same start (keeping the first attempt, with a note, if
    the retry does not converge either). Never raises for one job's sake: a job that
    cannot be solved gives a `Refit` with ``result=None`` and the reason.
    `progress(label)` is called on the host as each job finishes.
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
    """Worth a retry by the next solver: it ran but did not converge."""
    return refit.result is not None and not refit.result.converged


def solve_outcomes(jobs, indices, solver_name) -> dict:
    """``{index: Outcome}`` of the jobs `indices` (one shape group: `_shape_key`)
    solved with `solver_name` through one compiled program (padded alike); raises
    what the solve raises."""
    members = {i: _padded_member(jobs[i].problem, jobs[i].start, jobs[i].width) for i in indices}
    corrections = _corrections.Corrections(jobs[indices[0]].problem.evaluation, solver_name, slots=SLOTS,
                                           window=WINDOW, max_steps=policy.MAX_ITERATIONS)
    return _corrections.run(corrections, indices, lambda ids: _corrections.stack([members[i] for i in ids]))


def _solve_group(jobs, indices, refits, solver_name):
    if not indices:
        return
    try:
        outcomes = solve_outcomes(jobs, indices, solver_name)
    except (FreeflightError, ArithmeticError, ValueError, RuntimeError) as error:
        for i in indices:
            refits[i] = Refit(None, error=f"solve failed: {error}")
        return
    for i in indices:
        refits[i] = _assemble(jobs[i], outcomes[i], solver_name)


def _assemble(job, outcome, label) -> Refit:
    """The `Refit` of one job from its outcome (the padding dropped)."""
    p = len(job.start)
    if _corrections.outcome_status(outcome) == "start-failed":
        return Refit(None, error="the starting values do not integrate")
    trimmed = dataclasses.replace(outcome, theta=outcome.theta[:p], start=outcome.start[:p],
                                  scale=outcome.scale[:p], jacobian=outcome.jacobian[:, :p],
                                  history_y=outcome.history_y[..., :p])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # identifiability messages stay in result.warnings
            result = make_result(job.problem, trimmed, solver=label)
    except (FreeflightError, ArithmeticError, ValueError, AssertionError, np.linalg.LinAlgError) as error:
        return Refit(None, error=f"the result could not be assembled: {error}")
    finite = np.all(np.isfinite(trimmed.residuals)) and np.all(np.isfinite(trimmed.jacobian))
    if not finite:  # make_result fell back to the best iterate; the Jacobian held here is not its own
        return Refit(result, error="the final point did not integrate")
    return Refit(result, np.asarray(trimmed.residuals), np.asarray(trimmed.jacobian))
