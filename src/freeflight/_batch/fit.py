"""`fit_batch`: every flight its own member of the differential corrections, queued
through fixed slots on every device; failures rescued from the single-fit start
through the same queue; the results gathered.

A failing flight never changes the results of the others beyond the integration
tolerance (shared step sequences make results depend on the company a flight keeps
at the level of the integrator's rtol/atol).
"""

from __future__ import annotations

import dataclasses
import time
import types
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence

import jax
import numpy as np

from .. import _corrections
from .. import _noise
from .. import _policy as policy
from .. import _statistics
from .._data import for_model
from .._errors import FreeflightWarning, ParameterError
from .._evaluate import Evaluation
from .._problem import magnitude_problem
from .._simulate import Integrator
from .._cpu import one_blas_thread
from .plan import _check_flights, _guess_table, _members, _plan, _stacked
from .result import BatchResult, _readonly
from .starts import _batched_starts, _single_candidates

#: Slots per device when `chunk_size` is not given. On a CPU the cost per fit is
#: lowest near 64 (fewer pay per-step overhead, more share finer steps); an
#: accelerator wants thousands of flights in flight.
DEFAULT_CHUNK = {"cpu": 64}
DEFAULT_CHUNK_ACCELERATOR = 8192
#: Members handed to one call of the compiled program, as a fraction of the slots: a
#: call runs until its window is loaded, then returns (for progress and rescues),
#: the members in progress carried into the next call. Measured on 1,024 flights,
#: one device: windows of 16 members cost 12% more than windows of 1,024; 64 (one
#: per slot) reports progress every 64 flights at a cost within the noise.
WINDOW = 1.0
#: Converged flights whose integration `_check_integration` refits first.
CHECK_SAMPLE = 16
#: Flights sharing their stations with fewer others than this are fitted with their
#: own step sequences.
SHARED_AT_LEAST = 8


def _groups(stations: list, smallest: int) -> list:
    """Queue keys: flights with identical stations share one (one step sequence);
    flights whose stations few others share are pooled (own steps), key ``b""``."""
    counts: dict = {}
    for key in stations:
        counts[key] = counts.get(key, 0) + 1
    return [key if counts[key] >= smallest else b"" for key in stations]


def _slots(n: int, chunk: int) -> int:
    """Slots of a queue of `n` members on one device: `chunk`, or for fewer members
    the next power of two (so that few programs serve every batch size)."""
    return max(1, min(chunk, 1 << max(int(n - 1).bit_length(), 0)))


def fit_batch(
    model,
    flights,
    *,
    fix: Mapping[str, object] | None = None,
    free: Iterable[str] = (),
    guess=None,
    solver: str = "levenberg-marquardt",
    integrator: Integrator | None = None,
    max_iterations: int = policy.MAX_ITERATIONS,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    progress: Callable[[int, int], None] | None = None,
    shared_steps: bool | None = None,
    rescue: bool = True,
    noise=None,
    interpolation: Mapping[str, str] | None = None,
    check_integration: bool = True,
) -> BatchResult:
    """Fit `model` to every flight of `flights` independently, in compiled batches.

    **Arguments:**

    - `model`: a `Model` or a catalog name (``"pitch-cubic"``).
    - `flights`: `Flights`, a list of `Flight`, or a CSV path.
    - `fix`: ``{base: value}`` held fixed for every flight; a value is a number or
      an array of one value per flight (in flight order).
    - `free`: coefficients the model holds (``Model.held``) to fit instead.
    - `guess`: starting values: ``{base: number or per-flight array}``,
      ``{"name[flight]": number}``, or a DataFrame indexed by flight name with base
      names as columns. As in `fit`, a guess is a candidate: with `rescue`, each
      guessed flight is also fitted from the single fit's data-based start, and that
      fit replaces the guess's only if it is a better minimum
      (`policy.better_minimum`); ``info["rescued"]`` counts the replacements.
    - `solver`: a solver of `freeflight._policy` (default ``"levenberg-marquardt"``;
      ``"auto"`` also retries the flights it did not converge with damped
      Gauss-Newton; ``"gauss-newton"`` is the paper's undamped corrections).
    - `integrator`: solver and tolerances of the integration (`Integrator`).
    - `max_iterations`: solver steps per flight.
    - `chunk_size`: flights solved side by side per device (default 64 on a CPU,
      8192 on an accelerator); memory grows linearly with it.
    - `devices`: devices to spread the flights over (default ``jax.devices()``:
      every CPU core once `use_cpu_cores` was called, every GPU). In a
      multi-process run, each process fits its own flights on its own devices.
    - `progress`: called on the host as ``progress(done, total)`` (flights, rescues
      included in both once queued) after every window of the queue.
    - `shared_steps`: share one step sequence among flights with identical
      stations (default: yes where they are identical); False integrates each
      flight with its own steps.
    - `rescue`: refit flights that did not converge from the single fit's
      data-based start (`Problem.start_candidates` without the guess), as `fit`
      does with ``restart=True``; queued behind the others, and the refit replaces
      the first only if it converges. ``info["rescued"]`` counts them.
    - `noise`, `interpolation`: as in `fit`, for every flight; with
      ``"per-channel"`` each flight's own sigmas are estimated (its relaxation refits
      queued through the same program).
    - `check_integration`: `fit`'s check that the integration is fine enough for
      the noise (`_check_integration`: the flights of least noise first, all if they
      move), refitting finer the flights it moves by more than 1% of their noise
      (``info["tightened"]`` counts them); False skips it.

    **Returns:** a `BatchResult`. Flights that do not converge have NaN `values`
    and their status says why; they never alter the other flights' results. A
    flight holding a value of magnitude `freeflight._problem.LARGEST` (1e15) or more
    (which `fit` refuses with a `DataError`) is not fitted: its status is
    ``"refused"``, its `best` NaN, the reason (flight, row, column, limit) in
    ``info["refused"]`` and in a `FreeflightWarning`.

    Raises `DataError`/`ParameterError` for unusable input (naming the flight), and
    `ParameterError` when every unknown is fixed.
    """
    from .. import models

    with one_blas_thread():  # freeflight._cpu
        began = time.perf_counter()
        model = models.get(model)
        flights = for_model(model, flights)
        names = flights.names
        n = len(flights)
        if solver not in policy.SOLVERS:
            raise ParameterError(f"unknown solver {solver!r} for fit_batch; use one of {', '.join(policy.SOLVERS)}")
        policy.check_iterations(max_iterations)
        plan = _plan(model, n, fix, free, integrator, interpolation)
        _check_flights(plan, flights)
        noise = _noise.resolve(noise, model, flights, len(plan.free_bases))
        if noise.relax:
            for flight in flights:
                _noise.check_per_channel(model, [flight], len(plan.free_bases))
        refused = {i: why for i, why in enumerate(magnitude_problem(model, f) for f in flights) if why}
        if refused:
            shown = "; ".join(list(refused.values())[:3])
            shown += f"; ... ({len(refused)} in all)" if len(refused) > 3 else ""
            warnings.warn(f"fit_batch: {len(refused)} flight(s) not fitted (status refused): {shown}",
                          FreeflightWarning, stacklevel=2)
        guess_table = _guess_table(guess, plan, names)
        devices = tuple(devices or jax.devices())
        if jax.process_count() > 1:  # each process fits its own flights on its own devices
            devices = tuple(d for d in devices if d.process_index == jax.process_index()) or devices
        chunk = max(1, int(chunk_size or DEFAULT_CHUNK.get(devices[0].platform, DEFAULT_CHUNK_ACCELERATOR)))
        n_stations = max(f.n_stations for f in flights)
        n_knots = max([len(f.profile(p)[0]) for f in flights for p in model.profiles] or [2])
        stacked = _stacked(plan, flights, n_stations, n_knots)
        stacked = dataclasses.replace(stacked, weight=noise.weights(model, flights, np.shape(stacked.measured)))
        stations = [stacked.x[i].tobytes() for i in range(n)]
        active = [i for i in range(n) if i not in refused]  # a refused flight joins no queue, shares no steps
        groups = dict(zip(active, _groups([stations[i] for i in active], SHARED_AT_LEAST) if shared_steps is not False
                          else [b""] * len(active)))
        starts = _Starts(plan, flights, guess_table)
        outcomes: dict[int, object] = {i: _refused_outcome(i, stacked, len(plan.free_bases), int(max_iterations))
                                       for i in refused}
        modes, calls, shared_of = [], [], {}
        progressed = [len(refused)]
        if progress is not None:
            progress(len(refused), n)
        for key in sorted(set(groups.values()), key=lambda k: (k == b"", k)):
            rows = [i for i in active if groups[i] == key]
            shared = key != b"" or (shared_steps is not False and len({stations[i] for i in rows}) == 1)
            shared_of[key] = shared
            modes.append("shared-steps" if shared else "per-flight")
            slots = _slots(-(-len(rows) // len(devices)), chunk)
            window = max(1, int(WINDOW * slots))
            queue = rows
            for attempt in policy.attempts(solver):
                evaluation = Evaluation(model, plan.integrator.program, shared_steps=shared)
                corrections = _corrections.Corrections(evaluation, attempt, slots=slots, window=window,
                                                       max_steps=int(max_iterations))

                def follow_up(ids, outcome):
                    """A rescue (the single fit's data-based start) for each flight whose
                    vectorised or guessed start did not converge, and for each guessed
                    flight (a guess is a candidate, as in `fit`), queued behind the rest."""
                    if not rescue:
                        return None
                    each = (jax.tree.map(lambda a, r=r: a[r], outcome) for r in range(len(ids)))
                    return starts.rescues([i for i, row in zip(ids, each)
                                           if not _corrections.converged(row) or starts.is_guessed(i)])

                def report(done, total, base=progressed[0]):
                    if progress is not None:
                        progress(min(base + done, n), max(n, base + total))

                results = _corrections.run(corrections, queue, lambda ids: _members(plan, stacked, *starts.of(ids)),
                                           devices=devices if devices != tuple(jax.devices()[:1]) else None,
                                           follow_up=follow_up, progress=report, calls=calls)
                for ident, outcome in sorted(results.items()):
                    flight = starts.flight_of(ident)
                    if ident != flight and not _rescue_is_better(outcome, outcomes.get(flight), stacked, flight):
                        continue  # a rescue replaces the first fit only if it converges, to a better minimum
                    if ident != flight:
                        starts.rescued.add(flight)
                    outcomes[flight] = outcome
                queue = [i for i in rows if not _corrections.converged(outcomes[i])]
                if not queue:
                    break
                starts.restart(queue, {i: outcomes[i] for i in queue})  # the next solver from the same start
            progressed[0] += len(rows)
        queue = _Queue(model, plan, starts, groups, shared_of, devices, chunk, solver, int(max_iterations), calls)
        sigma = np.array([[noise.sigma.get(c, 1.0) for c in model.channel_names]] * n)
        if noise.relax:
            stacked, sigma = _relax(queue, stacked, outcomes)
        tightened = 0
        if check_integration:
            levels = sigma if noise.kind != "common" else np.array([[_sd(stacked, outcomes[i], i, len(plan.free_bases))]
                                                                       * len(model.channel_names) for i in range(n)])
            stacked, tightened = _check_integration(queue, stacked, outcomes, levels)
            if tightened:
                warnings.warn(f"fit_batch: the integration at rtol {plan.integrator.rtol:g} moved the fitted channels "
                              f"of {tightened} flight(s) by more than {policy.INTEGRATION_SHARE:g} of their noise; they "
                              "were refitted at tighter tolerances (info['tightened'])", FreeflightWarning, stacklevel=2)
        return _result(model, names, plan, stacked, outcomes, time.perf_counter() - began, modes, devices, chunk,
                       solver, starts, len(calls), refused, noise, sigma, tightened)


def _sd(stacked, outcome, i, p) -> float:
    """Flight i's standard deviation of fit (weighted residuals; NaN if it did not converge)."""
    if not _corrections.converged(outcome):
        return np.nan
    n = int(np.sum(np.asarray(stacked.mask[i]) > 0))
    return float(np.sqrt(np.sum(np.asarray(outcome.residuals) ** 2) / max(n - p, 1)))


class _Queue:
    """Refits of chosen flights of a batch from their solutions, through the queue
    of the corrections (grouped as the first pass was: shared steps where stations
    are shared), with the first solver of the batch's."""

    def __init__(self, model, plan, starts, groups, shared, devices, chunk, solver, max_iterations, calls):
        self.model, self.plan, self.starts, self.groups, self.shared = model, plan, starts, groups, shared
        self.devices, self.chunk, self.solver, self.max_iterations, self.calls = (devices, chunk, solver,
                                                                               max_iterations, calls)

    def refit(self, rows, stacked, outcomes) -> dict:
        """``{row: Outcome}`` of `rows` refitted on `stacked` from their outcomes' solutions."""
        for i in rows:
            self.starts._fixed_start[i] = np.asarray(outcomes[i].theta, dtype=float)
        results = {}
        for key in sorted({self.groups[i] for i in rows}, key=lambda k: (k == b"", k)):
            group = [i for i in rows if self.groups[i] == key]
            everyone = sum(1 for k in self.groups.values() if k == key)  # the first pass's program: no new compilation
            shared = self.shared[key]
            slots = _slots(-(-everyone // len(self.devices)), self.chunk)
            corrections = _corrections.Corrections(
                Evaluation(self.model, self.plan.integrator.program, shared_steps=shared),
                policy.attempts(self.solver)[0], slots=slots, window=max(1, int(WINDOW * slots)),
                max_steps=self.max_iterations)
            results.update(_corrections.run(
                corrections, group, lambda ids: _members(self.plan, stacked, *self.starts.of(ids)),
                devices=self.devices if self.devices != tuple(jax.devices()[:1]) else None, calls=self.calls))
        return results


def _units(stacked, outcome, i) -> np.ndarray:
    """Flight i's residuals ``(S, C)`` of `outcome` in the channels' units."""
    weight = np.asarray(stacked.weight[i])
    return np.asarray(outcome.residuals).reshape(weight.shape) / weight


def _finer(queue: _Queue, stacked, outcomes, rows, sigma):
    """``(stack at tolerances policy.TIGHTER times smaller, {row: finer outcome})``:
    `rows` (those not yet at `policy.FINEST_TOLERANCE`) refitted finer from their
    solutions, the outcomes kept where the fitted channels moved by more than
    `policy.INTEGRATION_SHARE` of their sigmas (`policy.integration_move`)."""
    tolerance = np.asarray(stacked.tolerance)
    trial = dataclasses.replace(stacked, tolerance=np.maximum(tolerance / policy.TIGHTER, policy.FINEST_TOLERANCE))
    rows = [i for i in rows if np.min(tolerance[i]) > policy.FINEST_TOLERANCE]
    refits = queue.refit(rows, trial, outcomes) if rows else {}
    return trial, {i: refit for i, refit in refits.items() if _corrections.converged(refit)
                   and policy.integration_move(_units(trial, refit, i), _units(stacked, outcomes[i], i), stacked.mask[i],
                                               sigma[i])[0] > policy.INTEGRATION_SHARE}


def _relax(queue: _Queue, stacked, outcomes):
    """The per-channel relaxation of `freeflight._noise` for every converged flight of
    a batch, each flight with its own sigmas: rounds of refits (from each flight's
    solution, through the same queue) until every flight's sigmas settle. Returns the
    re-weighted stack and the sigmas ``(N, C)``; a flight whose refit does not
    converge keeps that outcome (its status says so)."""
    channels = queue.model.channel_names
    used = np.array([1.0 / np.asarray(stacked.weight[i])[0] for i in range(len(outcomes))])
    for _ in range(policy.MAX_RELAXATIONS):
        todo, weight = [], np.array(stacked.weight)
        for i, outcome in outcomes.items():
            if not _corrections.converged(outcome):
                continue
            new = _noise.estimate(_units(stacked, outcome, i)[None], np.asarray(stacked.mask[i])[None],
                                  np.asarray(stacked.measured[i])[None], channels)
            if not _noise.settled(dict(zip(channels, used[i])), new):
                todo.append(i)
                used[i] = [new[c] for c in channels]
                weight[i] = np.where(np.asarray(stacked.mask[i]) > 0, 1.0 / used[i], 1.0)
        if not todo:
            break
        stacked = dataclasses.replace(stacked, weight=weight)
        outcomes.update(queue.refit(todo, stacked, outcomes))
    return stacked, used


def _check_integration(queue: _Queue, stacked, outcomes, sigma):
    """`fit`'s integration check for a batch (`freeflight._fit._check_integration`):
    the `CHECK_SAMPLE` converged flights of least noise are refitted at tolerances
    `policy.TIGHTER` times smaller; if the fitted channels of any move by more than
    `policy.INTEGRATION_SHARE` of their sigmas (``sigma (N, C)``), every converged
    flight is checked, and each that moves keeps its finer fit (at most
    `policy.TIGHTENINGS` times). Flights of one batch share an integration error of
    similar size, so the flights of least noise are the first to show it. Returns
    the stack (with each flight's tolerances) and how many flights were refitted
    finer."""
    tightened = set()
    rows = sorted((i for i, o in outcomes.items() if _corrections.converged(o)),
                  key=lambda i: float(np.nanmin(sigma[i])))
    candidates = rows[:CHECK_SAMPLE]
    for round_index in range(policy.TIGHTENINGS):
        trial, moved = _finer(queue, stacked, outcomes, candidates, sigma)
        if moved and round_index == 0:  # the sample moved: check every other flight too
            moved.update(_finer(queue, stacked, outcomes, rows[CHECK_SAMPLE:], sigma)[1])
        if not moved:
            break
        tolerance = np.array(stacked.tolerance)
        for i, refit in moved.items():
            outcomes[i], tolerance[i] = refit, np.asarray(trial.tolerance)[i]
            tightened.add(i)
        stacked = dataclasses.replace(stacked, tolerance=tolerance)
        candidates = list(moved)
    return stacked, len(tightened)


def _rescue_is_better(rescue, first, stacked, flight: int) -> bool:
    """Whether a rescue's `Outcome` replaces the flight's first one: it converged,
    and the first did not or reached a worse minimum (`policy.better_minimum`, the
    rule `fit` keeps a guess by)."""
    if not _corrections.converged(rescue):
        return False
    if first is None or not _corrections.converged(first):
        return True
    n = int(np.asarray(stacked.mask[flight]).sum())
    fits = [_statistics.statistics(np.asarray(o.residuals), np.asarray(o.jacobian), n) for o in (rescue, first)]
    return policy.better_minimum(np.asarray(rescue.theta), fits[0].stderr, float(fits[0].ssr), float(fits[0].sd),
                                 np.asarray(first.theta), float(fits[1].ssr), float(fits[1].sd))


def _refused_outcome(ident: int, stacked, p: int, max_iterations: int) -> _corrections.Outcome:
    """The outcome of a flight that is not fitted (a value beyond the magnitude
    limit): ``"start-failed"`` at no start (NaN), shaped like a solved one's."""
    m = int(np.prod(np.shape(stacked.mask)[1:]))
    nan = np.full(p, np.nan)
    return _corrections.Outcome(
        ident=np.asarray(ident), theta=nan, start=nan, scale=np.ones(p), status=np.asarray(_corrections.START_FAILED),
        steps=np.asarray(0), count=np.asarray(0), residuals=np.full(m, np.nan), jacobian=np.full((m, p), np.nan),
        history_loss=np.full(max_iterations + 2, np.inf), history_y=np.zeros((max_iterations + 2, 0)))


class _Starts:
    """The candidates of every member of a batch: the flight's guess, else the
    model's vectorised start (`Model.batch_start`) for flights at common stations,
    else the single fit's candidates (`Problem.start_candidates`); and rescues, new
    members (ids from N on) of a flight that start from the single fit's data-based
    candidates."""

    def __init__(self, plan, flights, guess_table):
        self.plan, self.flights, self.guess = plan, flights, guess_table
        self.n = len(flights)
        self.vectorised = np.zeros(self.n, bool)
        self.guessed = np.any(np.isfinite(guess_table), axis=1)
        self._rescue_of: dict[int, int] = {}  # rescue id -> flight
        self._fixed_start: dict[int, np.ndarray] = {}  # flight -> its start, for a later solver
        self.rescued: set[int] = set()

    def flight_of(self, ident: int) -> int:
        return self._rescue_of.get(ident, ident)

    def of(self, ids):
        """``(candidates (len(ids), K, p), counts, rows)`` for member ids."""
        ids = list(ids)
        tables, counts = [None] * len(ids), [0] * len(ids)
        fresh = [j for j, i in enumerate(ids) if i < self.n and i not in self._fixed_start]
        if fresh:
            table, count = self._first([ids[j] for j in fresh])
            for k, j in enumerate(fresh):
                tables[j], counts[j] = table[k], count[k]
        for j, i in enumerate(ids):
            if i in self._fixed_start:
                tables[j], counts[j] = self._fixed_start[i][None], 1
            elif i >= self.n:
                candidates = self._single(self._rescue_of[i], unguessed=True)
                tables[j], counts[j] = candidates, len(candidates)
        width = max(policy.CANDIDATES, -(-max(len(t) for t in tables) // policy.CANDIDATES) * policy.CANDIDATES)
        padded = np.stack([np.concatenate([t, np.repeat(t[-1:], width - len(t), axis=0)]) for t in tables])
        return padded, np.array(counts), np.array([self.flight_of(i) for i in ids])

    def _first(self, rows):
        table = self.guess[rows]
        if np.all(np.isfinite(table)):
            return table[:, None, :], np.ones(len(rows), int)
        starts = [None] * len(rows)
        batched = _batched_starts(self.plan, self.flights, np.asarray(rows), table)
        if batched is not None:
            candidates, usable, counts = batched
            self.vectorised[np.asarray(rows)[usable]] = True
            for k in np.flatnonzero(usable):
                starts[k] = candidates[k, : counts[k]]
        for k, flight in enumerate(rows):
            if starts[k] is None:
                starts[k] = self._single(flight)
        return starts, [len(c) for c in starts]

    def _single(self, flight, unguessed=False):
        guess = np.full(self.guess.shape[1], np.nan) if unguessed else self.guess[flight]
        return _single_candidates(self.plan, self.flights[flight], self.plan.fixed_values[flight], guess)

    def is_guessed(self, member: int) -> bool:
        """Whether `member` is a flight's first fit, from the user's guess."""
        return member < self.n and bool(self.guessed[member])

    def rescues(self, flights):
        """New member ids rescuing `flights` (those worth it: a vectorised start or a
        guess, which the single fit's data-based start may beat; once each)."""
        worth = [f for f in flights if f < self.n and (self.vectorised[f] or self.guessed[f])
                 and f not in self._rescue_of.values()]
        ids = list(range(self.n + len(self._rescue_of), self.n + len(self._rescue_of) + len(worth)))
        self._rescue_of.update(zip(ids, worth))
        return ids

    def restart(self, flights, outcomes):
        """Later members of `flights` start where their fits started (the chosen
        candidate), as ``"auto"``'s next solver does in `fit`."""
        for f in flights:
            self._fixed_start[f] = np.asarray(outcomes[f].start, dtype=float)


def _result(model, names, plan, stacked, outcomes, seconds, modes, devices, chunk, solver, starts,
            calls, refused: dict | None = None, noise=None, sigma=None, tightened: int = 0) -> BatchResult:
    """The `BatchResult` of every flight's final `Outcome` (statistics by
    `freeflight._statistics`, as a single fit's)."""
    n = len(names)
    rows = [outcomes[i] for i in range(n)]
    status = np.array([int(o.status) for o in rows])
    theta = np.stack([o.theta for o in rows])
    start = np.stack([o.start for o in rows])
    residuals = np.stack([o.residuals for o in rows])
    jacobian = np.stack([o.jacobian for o in rows])
    iterations = np.array([max(int(o.count) - 1, 0) for o in rows])
    steps = np.array([int(o.steps) for o in rows])
    n_obs = stacked.mask.reshape(n, -1).sum(axis=1).astype(int)
    started = status != _corrections.START_FAILED
    finite = started & np.all(np.isfinite(residuals), axis=1) & np.all(np.isfinite(jacobian), axis=(1, 2))
    stats = _statistics.statistics(np.where(finite[:, None], residuals, 0.0),
                                   np.where(finite[:, None, None], jacobian, 0.0), n_obs,
                                   scaled=noise is None or noise.estimated, layout=(1,) + np.shape(stacked.mask)[1:])
    refused = dict(refused or {})
    names_of_status = ["refused" if i in refused else _corrections.outcome_status(o) for i, o in enumerate(rows)]
    converged = np.array([name == "converged" for name in names_of_status], dtype=bool)
    sd = np.where(finite, stats.sd, np.nan)
    values = np.where(converged[:, None], theta, np.nan)
    stderr = np.where(converged[:, None], stats.stderr, np.nan)
    stderr_white = np.where(converged[:, None], stats.stderr_white, np.nan)
    stderr_dof = np.where(converged[:, None], stats.stderr_dof, np.nan)
    if noise is None or noise.kind == "common":
        sigma = np.repeat(sd[:, None], len(model.channel_names), axis=1)
    covariance = np.where(converged[:, None, None], stats.covariance, np.nan)
    return BatchResult(
        model=model,
        flights=tuple(names),
        free=plan.free_bases,
        values=_readonly(values),
        stderr=_readonly(stderr),
        best=_readonly(theta),
        start=_readonly(start),
        covariance=_readonly(covariance),
        converged=_readonly(converged, bool),
        status=tuple(names_of_status),
        iterations=_readonly(iterations, int),
        steps=_readonly(steps, int),
        sd=_readonly(sd),
        n_observations=_readonly(n_obs, int),
        stderr_white=_readonly(stderr_white),
        stderr_dof=_readonly(stderr_dof),
        noise=_readonly(sigma),
        noise_model="common" if noise is None else noise.kind,
        fixed=types.MappingProxyType({b: _readonly(plan.fixed_values[:, j]) for j, b in enumerate(plan.fixed_bases)}),
        info=types.MappingProxyType({
            "seconds": seconds, "fits_per_second": n / seconds if seconds > 0 else float("nan"),
            "chunks": calls, "chunk_size": chunk, "devices": len(devices), "modes": tuple(modes),
            "solver": solver, "rescued": len(starts.rescued), "vectorised_start": int(starts.vectorised.sum()),
            "refused": tuple(refused.values()), "tightened": tightened,
        }),
    )
