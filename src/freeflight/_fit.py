"""`fit`: differential corrections (Gauss-Newton / Levenberg-Marquardt, optimistix).

Each iteration integrates the equations of motion, takes the forward-mode Jacobian of
every observed channel at every station with respect to every unknown, and solves the
linearised least-squares problem for the corrections (the paper's Eq. 3-8; optimistix
solves it by QR, or by SVD for the Gauss-Newton solvers, rather than by forming the
normal equations of Eq. 7).

A fit is one member of the differential corrections of `freeflight._corrections`,
with the numerical policy of `freeflight._policy` (the same for `fit_batch` and
`diagnose`): the unknowns scaled by the Jacobian's column norms at the chosen start,
termination by optimistix's Cauchy criterion or the integration's noise floor, and
``solver="auto"``: Levenberg-Marquardt, then damped Gauss-Newton from the same start
if it does not converge. ``"gauss-newton"`` (plain, undamped), ``"damped-gauss-newton"``
and ``"levenberg-marquardt"`` can be chosen directly.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING

import numpy as np

from . import _corrections
from . import _noise
from . import _policy as policy
from ._compiled import PHASES, spent, timing
from ._cpu import one_blas_thread
from ._errors import FitError, FreeflightWarning, ParameterError, StartWarning
from ._problem import Problem
from ._result import FitResult, IterationRecord, make_result, residuals_in_units
from ._start import common_stations

if TYPE_CHECKING:
    import optimistix as optx


def fit(
    model,
    flights,
    *,
    fix: Mapping[str, float] | None = None,
    per_flight: Iterable[str] = (),
    free: Iterable[str] = (),
    guess: Mapping[str, float] | None = None,
    solver: str | optx.AbstractLeastSquaresSolver = "auto",
    integrator=None,
    max_iterations: int = policy.MAX_ITERATIONS,
    on_iteration: Callable[[IterationRecord], None] | None = None,
    restart: bool = True,
    noise=None,
    interpolation: Mapping[str, str] | None = None,
    check_integration: bool = True,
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
    - `guess`: starting values by name. A guess is a candidate, not a command: the
      fit from it (the data-based start filling in what it does not name) and the fit
      from the data-based start alone are both made, and the better one is returned
      (converged before not, then a distinct minimum of smaller sum of squares:
      `policy.better_minimum`; a tie keeps the guess); ``result.start`` says
      which (``"guess"`` or ``"data"``), and a `StartWarning` says when the guess lost.
    - `solver`: ``"auto"``, ``"levenberg-marquardt"``, ``"damped-gauss-newton"`` or
      ``"gauss-newton"`` (`freeflight._policy`), or an optimistix least-squares
      solver instance (e.g. ``optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)`` for
      a reference minimum), used as given.
    - `integrator`: solver and tolerances of the integration (`Integrator`).
    - `max_iterations`: budget of solver steps (accepted and rejected).
    - `on_iteration`: called on the host with an `IterationRecord` after each
      accepted correction (the CLI prints the paper-style log with it).
    - `restart`: False makes the guess the only start (no fit from the data-based
      start beside it).
    - `noise`: the noise model (`freeflight._noise`): ``"common"`` (one sigma,
      estimated; the default when every channel has the same unit),
      ``"per-channel"`` (one sigma per channel, estimated by maximum likelihood with
      the unknowns; the default when the channels' units differ or are not given),
      or ``{channel: sigma}`` of known sigmas (in the channels' units; per-station
      sigmas come from columns ``sigma_<channel>``, used by default when every
      channel has one). ``result.noise`` gives the sigmas.
    - `interpolation`: ``{profile: "cubic" | "linear" | "previous"}`` for the known
      profiles (default cubic; linear or zero-order hold for step-like inputs).
    - `check_integration`: check at the solution that the integration is fine
      enough for the noise (`_check_integration`: one refit at 100x tighter
      tolerances; with the default integrator, tightened and refitted where needed).
      False skips it.

    **Returns:** a `FitResult`. A fit that does not converge returns its best iterate
    with ``converged=False`` and the reason in ``status``/``message``.

    Raises `DataError`/`ParameterError` for unusable input (a value of magnitude 1e15
    or more, an unknown name, every unknown fixed, a `max_iterations` above
    `policy.LIMITS`), `TypeError` for an argument of the wrong type (`fix`/`guess`
    not a mapping, `per_flight`/`free` not names), and `FitError` when the starting
    values cannot be integrated (with a guess: neither the guess nor the data-based
    start).
    """
    from . import models

    began = time.perf_counter()
    with timing() as times, one_blas_thread():  # one BLAS thread: freeflight._cpu
        with spent("read"):
            problem = Problem.build(models.get(model), flights, fix=fix, per_flight=per_flight, free=free,
                                    integrator=integrator, noise=noise, interpolation=interpolation)
        check_options(solver, max_iterations)
        options = dict(solver=solver, max_iterations=max_iterations)
        with spent("start"):
            guessed = problem.start_candidates(guess)
            data = problem.start_candidates(None) if guess and restart else guessed
        if guessed.shape == data.shape and np.array_equal(guessed, data):
            result = dataclasses.replace(solve(problem, data, **options), start="guess" if guess else "data")
        else:
            result = _better_start(problem, guessed, data, options)
        if problem.noise.relax:
            result = relax(result, options)
        if check_integration:
            result = _check_integration(result, options, adjust=integrator is None)
        result = _check_scale(result)
    times["other"] = max(time.perf_counter() - began - sum(times.values()), 0.0)
    result = dataclasses.replace(result, timings={phase: times[phase] for phase in PHASES if phase in times})
    if on_iteration is not None:
        for record in result.log:
            on_iteration(record)
    return result


def _better_start(problem: Problem, guessed: np.ndarray, data: np.ndarray, options: dict) -> FitResult:
    """The better of the fits from the user's guess and from the data-based start
    (`_better`; a tie keeps the guess): a converged fit from a
    poor guess may sit in a worse minimum (the paper's Appendix: starting values from
    the data are what make the corrections converge)."""
    fits, failures, caught = {}, {}, {}
    for start, candidates in (("guess", guessed), ("data", data)):
        with warnings.catch_warnings(record=True) as caught[start]:  # only the kept fit's are shown
            warnings.simplefilter("always")
            try:
                fits[start] = dataclasses.replace(solve(problem, candidates, **options), start=start)
            except FitError as error:
                failures[start] = str(error)
    if not fits:
        raise FitError(f"neither the guess nor the data-based start integrates ({failures['guess']}); "
                       "give better guesses (guess={...})")
    best = fits.get("guess") or fits["data"]
    other = fits.get("data")
    if best is not other and other is not None and _better(other, best):
        best = other
    for warning in caught[best.start]:
        warnings.warn(warning.message, warning.category, stacklevel=3)
    if best.start == "guess":
        return best
    if "guess" in failures:
        why = f"it does not integrate for {', '.join(problem.failed_flights(guessed[0])) or 'some flight'}"
    elif not fits["guess"].converged:
        why = f"it did not converge: {fits['guess'].status}"
    else:
        why = f"it converged to a worse fit, sd {fits['guess'].sd:.4g} against {best.sd:.4g}"
    note = f"the fit from the given guess lost to the fit from the data-based start ({why})"
    warnings.warn(note, StartWarning, stacklevel=3)
    return dataclasses.replace(best, message=f"{note}; {best.message}", warnings=(note, *best.warnings), notes=(note,))


def relax(result: FitResult, options: dict) -> FitResult:
    """The per-channel maximum-likelihood fit from `result` (`freeflight._noise`):
    each channel's sigma set to the root mean square of its residuals, then refitted
    from the solution, until no sigma changes by more than `policy.RELAX_TOLERANCE`
    of itself. A relaxation that has not settled after `policy.MAX_RELAXATIONS`
    refits, or whose refit does not converge, says so in the result's warnings.
    The result's log and sd history run through every refit (each refit's weights
    are new, so the sd may step up where one begins)."""
    noise = result.problem.noise
    data = result.problem.data
    note, caught = None, []
    for count in range(1, policy.MAX_RELAXATIONS + 1):
        sigma = _noise.estimate(residuals_in_units(result.problem, result.residual_vector), data.mask, data.measured,
                                result.model.channel_names)
        if _noise.settled(noise.sigma, sigma):
            break
        noise = dataclasses.replace(noise, sigma=sigma)
        refit, caught = _quiet(result.problem.with_noise(noise), result.free_values, options)
        result = _continued(result, refit, "noise", relaxations=count)
        if not result.converged:
            note = f"the per-channel noise relaxation stopped: refit {count} did not converge ({result.status})"
            break
    else:
        note = (f"the per-channel noise did not settle in {policy.MAX_RELAXATIONS} refits (sigmas still changing by "
                f"more than {policy.RELAX_TOLERANCE:g})")
    _replay(caught)
    return _noted(result, note) if note else result


def _check_integration(result: FitResult, options: dict, *, adjust: bool) -> FitResult:
    """`result`, its integration checked at the solution: refitted from it at
    tolerances `policy.TIGHTER` times smaller (the same compiled program: the
    tolerances are data), the fitted channels may move by at most
    `policy.INTEGRATION_SHARE` of their sigmas (`result.noise`;
    `policy.integration_move`). Where they move more, with `adjust` (the default
    integrator) the finer fit is kept and checked again (at most
    `policy.TIGHTENINGS` times), and a warning says so; without it (the user's
    integrator) the result stays and a warning says how far off its integration is.
    A result that did not converge is returned as it is. A refit that is not kept
    is judged from its corrections alone (no `FitResult` is made of it)."""
    if not result.converged:
        return result
    kept = []
    for _ in range(policy.TIGHTENINGS if adjust else 1):
        coarse = result.problem.integrator
        if min(coarse.rtol, coarse.atol) <= policy.FINEST_TOLERANCE:
            break
        finer = dataclasses.replace(coarse, rtol=max(coarse.rtol / policy.TIGHTER, policy.FINEST_TOLERANCE),
                                    atol=max(coarse.atol / policy.TIGHTER, policy.FINEST_TOLERANCE))
        problem = result.problem.with_integrator(finer)
        try:
            name, outcome, notes = _converged(problem, result.free_values, options)
        except FitError:
            break
        if outcome is None:  # the finer corrections do not converge: nothing to compare
            break
        sigma = [result.noise.get(c) or 0.0 for c in result.model.channel_names]
        moved, k = policy.integration_move(residuals_in_units(problem, outcome.residuals),
                                           residuals_in_units(result.problem, result.residual_vector),
                                           problem.data.mask, sigma)
        if moved <= policy.INTEGRATION_SHARE:
            break
        where = (f"the integration at rtol {coarse.rtol:g}, atol {coarse.atol:g} moves the fitted "
                 f"{result.model.channel_names[k]} by {moved:.2g} of its sigma (more than {policy.INTEGRATION_SHARE:g})")
        if not adjust:
            result = _noted(result, f"{where}: tighten the integrator (e.g. Integrator(rtol={finer.rtol:g}, "
                                    f"atol={finer.atol:g}))")
            break
        with warnings.catch_warnings(record=True) as kept:  # shown once the last kept refit is known
            warnings.simplefilter("always")
            refit = make_result(problem, outcome, solver=name, notes=notes)
        result = _noted(_continued(result, refit, "integration"), f"{where}; refitted at rtol {finer.rtol:g}, "
                                                                  f"atol {finer.atol:g}")
    _replay(kept)
    return result


def _check_scale(result: FitResult) -> FitResult:
    """`result`, with a warning where it converged to residuals more than
    `policy.POOR_FIT` times what comparable fits reach (`poor_fit`): "converged"
    says the corrections stopped, not that the model describes the data."""
    why = poor_fit(result) if result.converged else None
    if why is None:
        return result
    return _noted(result, f"converged, but {why}{' ' if why.endswith(' or') else ': '}the model, its fixed values or "
                          "its start do not describe these data (`diagnose` looks for what is missing)")


def poor_fit(result: FitResult) -> str | None:
    """Why the residuals of `result` are more than `policy.POOR_FIT` times what
    comparable fits reach, or None: (1) with estimated noise, a channel's residual RMS
    against the data's own scatter about local cubics (`freeflight._noise.scatter`, an
    upper bound of white noise; noise correlated along the stations is partly
    followed by the cubics, and the reason then says it may be that); (2) a flight's
    residual RMS against the median of the other flights' (three flights or more);
    (3) with known sigmas, instead of (1), the residuals against them: a reduced
    chi-square above ``POOR_FIT^2``, or above ``STATED_SHARE^2`` where a chi-square
    test that allows for the residuals' autocorrelation rejects the sigmas
    (`policy.STATED_P`). Residuals below
    `policy.EXACT_SHARE` of the channel's largest measured value are exact data's
    integration error and never poor."""
    problem, limit = result.problem, policy.POOR_FIT
    mask = np.asarray(problem.data.mask) > 0
    residuals = residuals_in_units(problem, result.residual_vector)
    measured = np.abs(np.asarray(problem.data.measured))
    names = list(result.flights.names)
    for k, channel in enumerate(result.model.channel_names):
        used = mask[..., k]
        exact = policy.EXACT_SHARE * float(np.max(measured[..., k][used], initial=0.0))
        squares = np.where(used, residuals[..., k], 0.0) ** 2
        own = np.sqrt(squares.sum(axis=1) / np.maximum(used.sum(axis=1), 1))
        spread = np.full(len(names), np.nan)  # the data's scatter, once per set of common stations
        for stations, rows, indices in common_stations(result.flights, channel):
            spread[indices] = _noise.scatter_rows(stations, rows)
        usable = np.isfinite(spread) & problem.noise.estimated  # stated sigmas are the noise: (3) judges
        if usable.any():
            level = float(np.sqrt(squares[usable].sum() / used[usable].sum()))
            bound = float(np.sqrt(np.mean(spread[usable] ** 2)))
            if level > max(limit * bound, exact):
                worst = int(np.argmax(np.where(usable, own / np.maximum(spread, 1e-300), -np.inf)))
                most = f"; most in {names[worst]}" if usable.sum() > 1 else ""
                order, lag1 = result.residual_model.get(channel, (0, 0.0))
                colored = (f", and autocorrelated along the stations (lag-1 correlation {lag1:.2g}): the noise is "
                           "correlated (local cubics then follow part of it) or") if order > 0 else ""
                return (f"the {channel} residuals (RMS {level:.3g}) are {level / bound:.2g} times the data's own "
                        f"scatter about local cubics ({bound:.3g}{most}){colored}")
        if len(names) >= 3:
            ratio = own / np.maximum(_median_of_others(own), 1e-300)
            i = int(np.argmax(ratio))
            if ratio[i] > limit and own[i] > exact:
                return (f"the {channel} residuals of {names[i]} (RMS {own[i]:.3g}) are {ratio[i]:.2g} times the median "
                        f"of the other flights' (or its measurements are that much noisier)")
    if not problem.noise.estimated and result.chi_square is not None:
        reduced = result.reduced_chi_square
        if reduced > limit**2:
            return f"the residuals are {np.sqrt(reduced):.2g} times the stated sigmas (reduced chi-square {reduced:.3g})"
        if reduced > policy.STATED_SHARE**2:
            from ._statistics import stated_sigma_test

            dof, p = stated_sigma_test(result.chi_square, max(result.n_observations - result.n_free, 1),
                                       result.residual_correlation.values())
            if p < policy.STATED_P:
                return (f"the residuals are {np.sqrt(reduced):.3g} times the stated sigmas (reduced chi-square "
                        f"{reduced:.3g}; a chi-square test rejects the sigmas, p = {p:.2g} with {dof:.0f} degrees of "
                        "freedom allowing for the residuals' autocorrelation)")
    return None


def _quiet(problem: Problem, start, options: dict):
    """``(solve(problem, start), its warnings)``: a refit's warnings are kept, not
    shown, until the caller knows which refit it keeps (`_replay`)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        refit = solve(problem, start, **options)
    return refit, caught


def _replay(caught) -> None:
    """Show the warnings `_quiet` kept."""
    for warning in caught:
        warnings.warn(warning.message, warning.category, stacklevel=4)


def _continued(first: FitResult, refit: FitResult, why: str, **fields) -> FitResult:
    """`refit` (a fit from `first`'s solution) carrying `first`'s start, log and
    counts on: the log and sd history run through both (the refit's start is
    `first`'s end)."""
    log = list(first.log) + [dataclasses.replace(r, iteration=len(first.log) + i) for i, r in enumerate(refit.log[1:])]
    fields = {"relaxations": first.relaxations, **fields}
    return dataclasses.replace(refit, start=first.start, start_values=first.start_values, log=tuple(log),
                               sd_history=tuple(r.sd for r in log), iterations=len(log) - 1,
                               steps=first.steps + refit.steps, warnings=(*first.notes, *refit.warnings),
                               notes=first.notes, refits=(*first.refits, (len(first.log), why)) if len(refit.log) > 1
                               else first.refits, **fields)


def _median_of_others(values) -> np.ndarray:
    """For each of `values` ``(F,)``, F >= 2, the median of the others."""
    order = np.argsort(values)
    ranked, rank = values[order], np.empty(len(values), int)
    rank[order] = np.arange(len(values))
    m = len(values) - 1  # values left when one is taken out; the k-th of them:
    kth = lambda k: ranked[np.where(k < rank, k, k + 1)]  # noqa: E731
    return 0.5 * (kth((m - 1) // 2) + kth(m // 2))


def _noted(result: FitResult, note: str) -> FitResult:
    """`result` with `note` among its warnings (and warned)."""
    warnings.warn(note, FreeflightWarning, stacklevel=4)
    return dataclasses.replace(result, warnings=tuple(dict.fromkeys((*result.warnings, note))),
                               notes=(*result.notes, note))


def _better(a: FitResult, b: FitResult) -> bool:
    """Whether fit `a` beats fit `b`: converged before not; both converged, a better
    minimum (`policy.better_minimum`: a tie keeps `b`); neither, a smaller sum of
    squares."""
    if a.converged != b.converged:
        return a.converged
    if not a.converged:
        return a.ssr < b.ssr
    stderr = [np.nan if a.parameters[n].stderr is None else a.parameters[n].stderr for n in a.free]
    return policy.better_minimum(a.free_values, stderr, a.ssr, a.sd, b.free_values, b.ssr, b.sd)


def check_options(solver, max_iterations) -> None:
    """Raise `ParameterError` for an unknown solver or an unusable iteration budget
    (not a positive integer, or above `policy.LIMITS`), before any work."""
    if isinstance(solver, str):
        known = solver in policy.SOLVERS
    else:  # optimistix is imported by the caller who made the solver
        import optimistix as optx

        known = isinstance(solver, optx.AbstractLeastSquaresSolver)
    if not known:
        raise ParameterError(f"unknown solver {solver!r}; use one of {', '.join(policy.SOLVERS)}")
    policy.check_iterations(max_iterations)


def corrections(problem: Problem, solver, max_iterations: int, *, slots: int = 1,
                record: bool = True) -> _corrections.Corrections:
    """The compiled corrections a fit of `problem` runs with `solver` (a name or an
    optimistix solver); a one-slot joint fit of many flights solves by blocks
    (`Problem.blocks`)."""
    return _corrections.Corrections(problem.evaluation, solver, slots=slots, window=slots, max_steps=max_iterations,
                                    record=record, blocks=problem.blocks if slots == 1 else None)


def solve(
    problem: Problem,
    start: np.ndarray,
    *,
    solver: str | optx.AbstractLeastSquaresSolver = "auto",
    max_iterations: int = policy.MAX_ITERATIONS,
    on_iteration: Callable[[IterationRecord], None] | None = None,
) -> FitResult:
    """Differential corrections for a built `Problem` from `start`: free values
    ``(p,)``, or candidates ``(K, p)`` (`Problem.start_candidates`) of which the one
    closest to the data starts, chosen inside the compiled solve.

    The order of what is tried is `policy.attempts`: with each solver, the corrections
    from the chosen candidate and, if they do not converge, from each other candidate
    alone (a start that fits the data worse may still lie in the minimum's basin);
    the first solver that converges from some candidate gives the result (the
    converged fit of least sum of squares among its candidates), else the last
    solver's best.
    """
    check_options(solver, max_iterations)
    attempts, notes, best = policy.attempts(solver), [], None
    for number, (name, chosen, note) in enumerate(_attempts(problem, start, solver=solver,
                                                            max_iterations=max_iterations)):
        notes += [note] if note else []
        result = make_result(problem, chosen, solver=name, notes=notes)
        best = result if best is None or (not best.converged and result.ssr < best.ssr) else best
        if result.converged or number == len(attempts) - 1:
            best = result if result.converged else best
            if on_iteration is not None:
                for record in best.log:
                    on_iteration(record)
            return best
        notes.append(_restarted(name, result.status, attempts))
    raise AssertionError("unreachable")


def _converged(problem: Problem, start, options: dict):
    """``(solver name, outcome, notes)`` of the first of `solve`'s attempts that
    converges, without a `FitResult` (``outcome`` None where none does); converged
    as its `FitResult` would say (`outcome_status`)."""
    attempts, notes = policy.attempts(options.get("solver", "auto")), []
    for name, outcome, note in _attempts(problem, start, **options):
        notes += [note] if note else []
        status = _corrections.outcome_status(outcome)
        if status == "converged":
            return name, outcome, notes
        notes.append(_restarted(name, status, attempts))
    return None, None, notes


def _restarted(name: str, status: str, attempts) -> str:
    return f"{name} did not converge ({status}); restarted with {attempts[-1]}"


def _attempts(problem: Problem, start, *, solver="auto", max_iterations: int = policy.MAX_ITERATIONS):
    """The corrections of `solve`, one solver of `policy.attempts(solver)` at a time:
    yields ``(solver name, chosen outcome, note or None)``, the outcome (NumPy,
    trimmed to the problem's stations) the converged one of least sum of squares
    among the candidates tried (`solve`), the note saying where it came from when
    not from the start closest to the data. Raises `FitError` where the starting
    values do not integrate."""
    candidates = np.atleast_2d(np.asarray(start, dtype=float))
    padded, shape = problem.padded(), np.shape(problem.data.mask)
    members = [padded.member(candidates)] + [padded.member(c) for c in candidates] * (len(candidates) > 1)
    for attempt in policy.attempts(solver):
        name = attempt if isinstance(attempt, str) else type(attempt).__name__
        program = corrections(padded, attempt, int(max_iterations))
        ranked = _corrections.run(program, [0], lambda ids: _corrections.stack([members[0]]))[0]
        ranked = _corrections.trimmed(ranked, shape)
        if _corrections.outcome_status(ranked) == "start-failed":
            failed = problem.failed_flights(candidates[0])
            raise FitError(f"the starting values do not integrate for flight(s) {', '.join(failed) or '?'}; "
                           "give better guesses (guess={...})")
        outcomes = [ranked]
        if not _corrections.converged(ranked) and len(members) > 1:
            others = [i for i in range(1, len(members))
                      if not np.array_equal(members[i].candidates[0], ranked.start)]
            alone = _corrections.run(program, others, lambda ids: _corrections.stack([members[i] for i in ids]))
            outcomes += [_corrections.trimmed(alone[i], shape) for i in others
                         if _corrections.outcome_status(alone[i]) != "start-failed"]
        chosen = min(outcomes, key=lambda o: (not _corrections.converged(o),
                                             float(np.sum(np.asarray(o.residuals) ** 2))))
        note = None
        if chosen is not ranked:
            note = (f"{name} did not converge from the start closest to the data; converged from "
                    "another start candidate" if _corrections.converged(chosen) else
                    f"{name} did not converge from any start candidate")
        yield name, chosen, note
