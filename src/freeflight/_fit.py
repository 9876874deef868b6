"""`fit`: differential corrections (Gauss-Newton / Levenberg-Marquardt, optimistix).

Each iteration integrates the equations of motion, takes the forward-mode Jacobian of
every observed angle at every station with respect to every unknown, and solves the
linearised least-squares problem for the corrections (the paper's Eq. 3-8; optimistix
solves it by QR rather than by forming the normal equations of Eq. 7).

Unknowns are scaled internally by the norms of the Jacobian's columns at the start,
so a coefficient of 1e-5 and an angle of 10 degrees are treated alike: a unit change
of a scaled unknown changes the residuals by about one degree (root sum of squares).
Termination is optimistix's Cauchy criterion on the scaled unknowns and the residuals.

``solver="auto"`` (the default) runs Levenberg-Marquardt: Gauss-Newton corrections
(the paper's method) inside a trust region, so a trial point whose integration fails
(blow-up, step budget) or that raises the sum of squares is a rejected step, never a
result. If it does not converge, Gauss-Newton with a backtracking line search
(`DampedGaussNewton`) restarts from the same start. Measured (benchmarks B1, case 1):
from starts 20-30% off, the damped Gauss-Newton sometimes settles in a wrong local
minimum (sd 12 deg, or 0.39 deg on exact data) where Levenberg-Marquardt reaches the
right one, at one or two more iterations. ``"gauss-newton"`` (plain, undamped),
``"damped-gauss-newton"`` and ``"levenberg-marquardt"`` can be chosen directly.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Callable, Iterable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._errors import FitError, StartWarning
from ._problem import Known, Problem, scaled_residuals
from ._result import FitResult, IterationRecord, make_result
from ._simulate import Integrator

#: Termination tolerances on the scaled unknowns and on the residuals (degrees).
#: A scaled unknown moves the residuals by about one degree per unit, so 1e-5 stops
#: when the corrections are a few millionths of a typical standard error (measured:
#: coefficients within 4e-7 relative of a 1e-8 fit, in a third of the iterations).
RTOL = 1e-5
ATOL = 1e-5

# The iteration history is kept in the compiled loop's own state, without a host
# callback (a program with one is never stored by JAX's persistent compilation cache):
# the inner solver's `verbose` hands the fields of the step being traced (tracers of
# that same trace) to `_Recording.step` through this list, which stores them.
_FIELDS: list = []


def _stash(**fields):
    """`verbose` of a recorded solver: called by optimistix at trace time in each step."""
    _FIELDS.append(fields)


def _silent(**fields):
    """No iteration log."""


class _Recording(optx.AbstractLeastSquaresSolver):
    """`inner` (whose ``verbose`` is `_stash`), also keeping the trial point, its
    loss and the step counts of every step in its state (``steps + 1`` slots)."""

    inner: optx.AbstractLeastSquaresSolver
    steps: int = eqx.field(static=True)
    rtol: float
    atol: float
    norm: Callable

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        slots = self.steps + 1
        history = dict(count=jnp.asarray(0), step=jnp.zeros(slots, int), accepted=jnp.zeros(slots, int),
                       loss=jnp.full(slots, jnp.inf), y=jnp.zeros((slots,) + jnp.shape(y)))
        return self.inner.init(fn, y, args, options, f_struct, aux_struct, tags), history

    def step(self, fn, y, args, options, state, tags):
        inner, history = state
        del _FIELDS[:]
        new_y, inner, aux = self.inner.step(fn, y, args, options, inner, tags)
        fields, k = _FIELDS.pop(), history["count"]
        history = dict(count=k + 1, step=history["step"].at[k].set(fields["num_steps"][1]),
                       accepted=history["accepted"].at[k].set(fields["accepted_steps"][1]),
                       loss=history["loss"].at[k].set(fields["loss_this_step"][1]),
                       y=history["y"].at[k].set(fields["y"][1]))
        return new_y, (inner, history), aux

    def terminate(self, fn, y, args, options, state, tags):
        return self.inner.terminate(fn, y, args, options, state[0], tags)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state[0], tags, result)


def recording(solver, steps: int) -> _Recording:
    """`solver` (made by `make_solver(..., record=True)`) keeping its history."""
    return _Recording(solver, steps, solver.rtol, solver.atol, solver.norm)


#: The corrections end once the full Gauss-Newton correction from the current point
#: would lower the sum of squares by less than ``NOISE_FLOOR * rtol`` of it (`rtol`:
#: the integrator's): below the integration's own noise in the sum of squares
#: (measured ~3e-8 relative at rtol 1e-6 on the B1 and Gemini flights), where a trial
#: step's outcome is noise. Such a correction is worth under
#: ``sqrt(NOISE_FLOOR * rtol * (n - p))`` standard errors (~1e-3 at rtol 1e-6). Without
#: it, the fit of one B1 flight spent 15 of its 29 steps rejecting noise at the minimum.
NOISE_FLOOR = 0.1


class _Floored(optx.AbstractLeastSquaresSolver):
    """`inner`, also terminating (converged) once the Gauss-Newton correction from the
    last accepted point would gain less than `floor` of its sum of squares."""

    inner: optx.AbstractLeastSquaresSolver
    floor: float
    rtol: float
    atol: float
    norm: Callable

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return self.inner.init(fn, y, args, options, f_struct, aux_struct, tags)

    def step(self, fn, y, args, options, state, tags):
        return self.inner.step(fn, y, args, options, state, tags)

    def terminate(self, fn, y, args, options, state, tags):
        done, result = self.inner.terminate(fn, y, args, options, state, tags)
        residual = state.f_info.residual
        # Reduced QR: Q spans at least the Jacobian's range, so a rank-deficient
        # Jacobian can only overstate the gain (never stops early).
        q = jnp.linalg.qr(state.f_info.jac.as_matrix())[0]
        gain, loss = jnp.sum((q.T @ residual) ** 2), jnp.sum(residual**2)
        floored = ~state.first_step & jnp.isfinite(loss) & (gain <= self.floor * loss)
        return done | floored, optx.RESULTS.where(done, result, optx.RESULTS.successful)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state, tags, result)


def floored(solver, rtol: float) -> _Floored:
    """`solver` (an optimistix Gauss-Newton solver) ending at the noise of an
    integration at relative tolerance `rtol` (`Integrator.rtol`)."""
    return _Floored(solver, NOISE_FLOOR * rtol, solver.rtol, solver.atol, solver.norm)


class DampedGaussNewton(optx.AbstractGaussNewton):
    """Gauss-Newton corrections with a backtracking (Armijo) line search.

    The paper's full Gauss-Newton step is tried first at every iteration; if it does
    not reduce the sum of squares enough, or its integration fails, it is halved
    until it does. Assembled from optimistix parts: `NewtonDescent` +
    `BacktrackingArmijo`.
    """

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.NewtonDescent = optx.NewtonDescent()
    search: optx.BacktrackingArmijo = optx.BacktrackingArmijo(decrease_factor=0.5, slope=0.1)
    verbose: Callable = _silent


#: Levenberg-Marquardt's trust region: widened tenfold after a step whose actual
#: reduction is at least 3/4 of the predicted one (optimistix's default: 3.5x above
#: 0.99), shrunk fourfold below 1/100. Measured on the Gemini problem: from the
#: data-based start 10 iterations instead of 21; from 40 random starts 20% off, the
#: same 36 reach the minimum, in a median 11 iterations instead of 15.
class TrustRegion(optx.ClassicalTrustRegion):
    """`optx.ClassicalTrustRegion`, also accepting a step whose actual and predicted
    changes of the sum of squares are both below `negligible` of it (MINPACK's
    ``ftol`` test). At the minimum the next correction is ~1e-11 and its actual
    change pure rounding (~1e-14 relative), which fails the ratio test half the
    time: measured on the Gemini problem, 14 rejected steps (each a forward-mode
    integration) before optimistix's termination test was met. Accepted, its
    negligible step meets that test at once. A step this small is worth under
    ~1e-4 standard errors."""

    negligible: float = 1e-10

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, new_state = super().step(first_step, y, y_eval, f_info, f_eval_info, state)
        f = f_info.as_min()
        predicted = self.predict_reduction(jax.tree.map(jnp.subtract, y_eval, y), f_info)
        negligible = (jnp.abs(f_eval_info.as_min() - f) <= self.negligible * f) & (-predicted <= self.negligible * f)
        return step_size, accept | negligible, result, new_state


TRUST_REGION = TrustRegion(high_cutoff=0.75, high_constant=10.0)


def make_solver(name: str, rtol: float = RTOL, atol: float = ATOL, record: bool = False):
    """The optimistix solver called `name` (see `fit`'s ``solver`` argument)."""
    verbose = _stash if record else _silent
    if name == "damped-gauss-newton":
        return DampedGaussNewton(rtol=rtol, atol=atol, verbose=verbose)
    if name == "gauss-newton":
        return optx.GaussNewton(rtol=rtol, atol=atol, verbose=verbose)
    if name == "levenberg-marquardt":
        solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=verbose)
        return eqx.tree_at(lambda s: s.search, solver, TRUST_REGION)
    raise ValueError(
        f"unknown solver {name!r}; use 'auto', 'damped-gauss-newton', 'gauss-newton' or 'levenberg-marquardt'"
    )


class Objective(eqx.Module):
    """``(u, arrays) -> (residuals, (residuals, jacobian))`` for optimistix (the
    Jacobian with respect to ``u``); model and integrator static."""

    model: object = eqx.field(static=True)
    integrator: Integrator = eqx.field(static=True)

    def __call__(self, u, arrays):
        residuals, jacobian = scaled_residuals(self.model, self.integrator, u, arrays)
        return residuals, (residuals, jacobian)


def column_scale(jacobian):
    """``1 / ||column||``: the change of each unknown that moves the residuals by one
    degree (1 where a column is zero or not finite)."""
    norms = jnp.linalg.norm(jacobian, axis=0)
    usable = jnp.isfinite(norms) & (norms > 0)
    return jnp.where(usable, 1.0 / jnp.where(usable, norms, 1.0), 1.0)


class _Ranked(optx.AbstractLeastSquaresSolver):
    """`inner`, first evaluating each of the `candidates` ``(K, p)`` and starting from
    the one with the smallest sum of squares, the unknowns scaled by its Jacobian.

    Its first K steps are inner steps from each candidate (a fresh inner state, scale
    1), whose evaluation (the objective's `aux`: residuals and Jacobian) is kept if
    it is the best so far; step K starts `inner` afresh from the chosen candidate,
    handing it the kept evaluation (`Known`) instead of integrating again. Every
    integration is an inner step's: the compiled solve holds one copy of the
    forward-mode integration (a separate evaluation of the candidates was a second
    copy: ~0.6 s more XLA compilation in a fresh process). If every candidate fails
    (``loss`` stays ``inf``), the solve ends after the K candidate steps."""

    inner: optx.AbstractLeastSquaresSolver
    candidates: jax.Array
    rtol: float
    atol: float
    norm: Callable

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        p = self.candidates.shape[1]
        fresh = self.inner.init(fn, y, args, options, f_struct, aux_struct, tags)
        residuals, jacobian = (jnp.zeros(s.shape, s.dtype) for s in aux_struct)
        return dict(k=jnp.asarray(0), loss=jnp.asarray(jnp.inf), start=self.candidates[0], scale=jnp.ones(p),
                    residuals=residuals, jacobian=jacobian, inner=fresh, fresh=fresh)

    def step(self, fn, y, args, options, state, tags):
        k, count = state["k"], self.candidates.shape[0]
        ranking, fresh = k < count, k <= count
        candidate = self.candidates[jnp.minimum(k, count - 1)]
        here = eqx.tree_at(lambda a: (a.start, a.scale, a.known), args, (
            jnp.where(ranking, candidate, state["start"]), jnp.where(ranking, 1.0, state["scale"]),
            Known(k == count, state["residuals"], state["jacobian"])))
        inner = jax.tree.map(lambda new, old: jnp.where(fresh, new, old) if eqx.is_array(new) else new,
                             state["fresh"], state["inner"])
        y, inner, aux = self.inner.step(fn, jnp.where(fresh, jnp.zeros_like(y), y), here, options, inner, tags)
        residuals, jacobian = aux
        loss = 0.5 * jnp.sum(residuals**2)
        better = ranking & jnp.isfinite(loss) & (loss < state["loss"])

        def keep(new, old):
            return jnp.where(better, new, old)

        state = dict(state, k=k + 1, inner=inner, loss=keep(loss, state["loss"]),
                     start=keep(here.start, state["start"]), scale=keep(column_scale(jacobian), state["scale"]),
                     residuals=keep(residuals, state["residuals"]), jacobian=keep(jacobian, state["jacobian"]))
        return y, state, aux

    def terminate(self, fn, y, args, options, state, tags):
        done, result = self.inner.terminate(fn, y, args, options, state["inner"], tags)
        started = state["k"] > self.candidates.shape[0]
        failed = (state["k"] == self.candidates.shape[0]) & ~jnp.isfinite(state["loss"])
        result = optx.RESULTS.where(failed, optx.RESULTS.nonlinear_divergence,
                                    optx.RESULTS.where(started, result, optx.RESULTS.successful))
        return (started & done) | failed, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state["inner"], tags, result)


@eqx.filter_jit
def run_solver(objective, solver, arrays, max_steps):
    """One compiled differential-corrections solve.

    ``arrays.start`` is one start ``(p,)`` or candidates ``(K, p)``: each candidate's
    residuals and Jacobian are evaluated (`_Ranked`: the solver's own evaluations),
    and the one with the smallest sum of squares starts the corrections, its
    Jacobian scaling the unknowns. `max_steps` counts the corrections only. Returns
    what the result needs: ``(theta, scale, code, steps, start_ok, residuals,
    jacobian, start, history)``, the Jacobian with respect to theta at the solution,
    `start` the candidate used.
    """
    candidates = jnp.reshape(arrays.start, (-1, arrays.start.shape[-1]))
    count, p = candidates.shape
    ranked = _Ranked(solver, candidates, solver.rtol, solver.atol, solver.norm)
    n = arrays.data.mask.size
    arrays = dataclasses.replace(arrays, start=candidates[0], scale=jnp.ones(p),
                                 known=Known(jnp.asarray(False), jnp.zeros(n), jnp.zeros((n, p))))
    solution = optx.least_squares(objective, ranked, jnp.zeros(p), arrays, has_aux=True,
                                  max_steps=max_steps + count, throw=False)
    outer = solution.state
    state, history = outer["inner"] if isinstance(solver, _Recording) else (outer["inner"], {})
    # The Jacobian at the last accepted point is in the solver's state already
    # (materialised by `scaled_residuals`' JVP): no second copy of the integration.
    start, scale = outer["start"], outer["scale"]
    jacobian = state.f_info.jac.as_matrix()
    theta = start + scale * solution.value
    return (theta, scale, solution.result._value, solution.stats["num_steps"] - count, jnp.isfinite(outer["loss"]),
            state.f_info.residual, jacobian / scale, start, history)


def fit(
    model,
    flights,
    *,
    fix: Mapping[str, float] | None = None,
    per_flight: Iterable[str] = (),
    free: Iterable[str] = (),
    guess: Mapping[str, float] | None = None,
    solver: str | optx.AbstractLeastSquaresSolver = "auto",
    integrator: Integrator | None = None,
    max_iterations: int = 100,
    on_iteration: Callable[[IterationRecord], None] | None = None,
    restart: bool = True,
) -> FitResult:
    """Fit `model` to `flights` by differential corrections.

    **Arguments:**

    - `model`: a `Model` or a catalog name (``"pitch-cubic"``).
    - `flights`: `Flights`, a `Flight`, a list of them, or a CSV path.
    - `fix`: ``{name: value}`` to hold fixed; a base name (``"C2"``, ``"alpha0"``)
      fixes it for every flight, ``"alpha0[run575]"`` for one.
    - `per_flight`: coefficients each flight has its own value of (``"C3"``), or
      that one flight has its own of (``"C3[run582]"``); others are shared.
    - `free`: coefficients the model holds (``Model.held``) to fit instead.
    - `guess`: starting values by name; a user guess overrides the model's
      data-based starting values (but see `restart`).
    - `solver`: ``"auto"``, ``"levenberg-marquardt"``, ``"damped-gauss-newton"``,
      ``"gauss-newton"`` or an optimistix least-squares solver instance.
    - `integrator`: solver and tolerances of the integration (`Integrator`).
    - `max_iterations`: budget of solver steps.
    - `on_iteration`: called on the host with an `IterationRecord` after each
      accepted correction (the CLI prints the paper-style log with it).
    - `restart`: when a `guess` was given and the fit from it fails (the guess does
      not integrate, or the corrections do not converge), fit again from the
      data-based start, keep that fit if it is better, and say so (a `StartWarning`,
      and in ``message`` and ``warnings``). False: the guess is the only start.

    **Returns:** a `FitResult`. A fit that does not converge returns its best iterate
    with ``converged=False`` and the reason in ``status``/``message``.

    Raises `DataError`/`ParameterError` for unusable input and `FitError` when the
    starting values cannot be integrated (with `restart`: neither the guess nor the
    data-based start).
    """
    from . import models

    problem = Problem.build(models.get(model), flights, fix=fix, per_flight=per_flight, free=free,
                            integrator=integrator)
    options = dict(solver=solver, max_iterations=max_iterations, on_iteration=on_iteration)
    start = problem.start_candidates(guess)
    if not guess or not restart:
        return solve(problem, start, **options)
    return _with_restart(problem, start, options)


def _with_restart(problem: Problem, start: np.ndarray, options: dict) -> FitResult:
    """The fit from the guess `start` (candidates ``(K, p)``); if it fails, the better
    of it and the fit from the data-based start (the paper's Appendix: starting
    values from the data are what make the corrections converge from a poor guess)."""
    try:
        first, why = solve(problem, start, **options), None
    except FitError:  # every candidate failed, the first among them
        first, why = None, f"it does not integrate for {', '.join(problem.failed_flights(start[0])) or '?'}"
    if first is not None:
        if first.converged:
            return first
        why = f"it did not converge: {first.status}"
    data_start = problem.start_candidates(None)
    if data_start.shape == start.shape and np.allclose(data_start, start, rtol=1e-12, atol=0):
        if first is None:
            raise FitError(f"the starting values do not integrate ({why}); give better guesses (guess={{...}})")
        return first
    try:
        again = solve(problem, data_start, **options)
    except FitError:
        if first is None:
            raise FitError(f"neither the guess nor the data-based start integrates ({why}); "
                           "give better guesses (guess={...})") from None
        return first
    if first is not None and not again.converged and again.ssr >= first.ssr:
        return first
    note = f"the fit from the given guess failed ({why}); fitted again from the data-based start"
    warnings.warn(note, StartWarning, stacklevel=3)
    return dataclasses.replace(again, message=f"{note}; {again.message}", warnings=(note, *again.warnings))


@functools.lru_cache(maxsize=64)
def _recorded(name: str, rtol: float, max_iterations: int) -> _Recording:
    """The solver `name`, ending at the noise of an integration at `rtol` and keeping
    its history: built once per setting (constructing it took ~0.2 ms of a 5 ms fit)."""
    return recording(floored(make_solver(name, record=True), rtol), max_iterations)


def solve(
    problem: Problem,
    start: np.ndarray,
    *,
    solver="auto",
    max_iterations: int = 100,
    on_iteration: Callable[[IterationRecord], None] | None = None,
) -> FitResult:
    """Differential corrections for a built `Problem` from `start`: free values
    ``(p,)``, or candidates ``(K, p)`` (`Problem.start_candidates`) of which the one
    closest to the data starts, chosen inside the compiled solve."""
    candidates = np.asarray(start, dtype=float)
    arrays = problem.arrays(candidates, np.ones(candidates.shape[-1]))
    objective = Objective(problem.model, problem.integrator)
    attempts = ["levenberg-marquardt", "damped-gauss-newton"] if solver == "auto" else [solver]
    notes = []
    for attempt in attempts:
        chosen = _recorded(attempt, problem.integrator.rtol, max_iterations) if isinstance(attempt, str) else attempt
        label = attempt if isinstance(attempt, str) else type(attempt).__name__
        *outputs, log = run_solver(objective, chosen, arrays, max_iterations)
        theta, scale, code, steps, start_ok, residuals, jacobian, start = (np.asarray(o) for o in outputs)
        log = {k: np.asarray(v) for k, v in log.items()}
        history = [(int(log["step"][i]), int(log["accepted"][i]), float(log["loss"][i]), log["y"][i])
                   for i in range(int(log.get("count", 0)))]
        if not start_ok:
            failed = problem.failed_flights(start)
            raise FitError(
                f"the starting values do not integrate for flight(s) {', '.join(failed) or '?'}; "
                "give better guesses (guess={...})"
            )
        iterates = _accepted_iterates(history, (theta - start) / scale)
        records = _iteration_records(problem, iterates, start, scale)
        if on_iteration is not None:
            for record in records:
                on_iteration(record)
        result = make_result(problem, theta, residuals, jacobian, code=int(code), solver=label,
                             records=records, notes=notes, best=_best(iterates, start, scale))
        if result.converged or attempt is attempts[-1]:
            return result
        notes.append(f"{label} did not converge ({result.status}); restarted with {attempts[-1]}")
    raise AssertionError("unreachable")


def _accepted_iterates(history, u_final):
    """``[(loss, u)]`` of the accepted iterates in order, the start first.

    optimistix reports, at each step, the trial point it evaluates and how many steps
    it had accepted before; a trial point was accepted when the next step's count is
    larger. The final point returned by the solver is the last accepted one.
    """
    iterates = []
    for (step, accepted, loss, y), following in zip(history, history[1:]):
        if following[1] > accepted:
            iterates.append((loss, y))
    if history:
        last_loss, last_y = history[-1][2], history[-1][3]
        if np.allclose(last_y, u_final, rtol=0, atol=1e-12) and np.isfinite(last_loss):
            iterates.append((last_loss, last_y))
    return iterates


def _best(iterates, start, scale):
    finite = [(loss, u) for loss, u in iterates if np.isfinite(loss)]
    if not finite:
        return start
    return start + scale * min(finite, key=lambda item: item[0])[1]


def _iteration_records(problem, iterates, start, scale):
    dof = max(problem.n_observations - len(problem.free), 1)
    records, previous = [], None
    for index, (loss, u) in enumerate(iterates):
        theta = start + scale * u
        correction = 0.0 if previous is None else float(
            np.max(np.abs(theta - previous) / np.maximum(np.abs(theta), np.abs(previous)).clip(1e-300))
        ) if theta.size else 0.0
        records.append(IterationRecord(index, float(np.sqrt(2 * loss / dof)), correction))
        previous = theta
    return records
