"""`diagnose`: fit, check the residuals, try nested extensions, keep what the data demand.

The rule (also in `Diagnosis.rule` and docs/diagnosis.md). In each round the current
fit (n measured values, p0 unknowns, sum of squares SSR0) is extended by every
candidate of every extension that applies; candidate i adds k_i unknowns and refits
to SSR1. It is accepted when all of these hold:

1. its refit converged;
2. the nested-model F-test is significant after a Bonferroni correction for the m
   candidates of the round::

       F = ((SSR0 - SSR1) / k) / (SSR1 / (n - p0 - k)) / inflation,   p = P(F(k, nu) > F) < alpha / m

   ``inflation`` is 1 for white residuals; for colored ones (the extended fit's
   residual model, `FitResult.residual_model`) it is ``W_white / W``, the ratio of
   the Wald statistics of the added unknowns with the white-noise covariance and
   with the covariance that allows for the correlation (`wald_statistics`), and
   ``nu = n - p0 - k`` is capped by the Satterthwaite degrees of freedom and by
   the `effective_observations` less the unknowns;
3. it lowers the BIC: ``delta_bic = BIC1 - BIC0 < 0`` (its likelihood part divided
   by the same inflation);
4. where the data allow held-out validation, it predicts held-out stations better:
   ``holdout_gain = 1 - E1 / E0 > 0``. E is the squared prediction error of K-fold
   cross-validation (K = 5; fold j holds out the j-th contiguous fifth of each
   flight's stations, and, where the extended fit's residuals are correlated, the
   stations within their correlation length of it are left out of the training
   set: h-block cross-validation; both models are refitted on the training stations
   by one Gauss-Newton correction from their full-data solution, exact for a model
   linear in its unknowns). Data with fewer than 15 measured stations in some
   flight and channel are too short: the rule falls back to 1-3 and says so.

Of the accepted candidates the one with the lowest BIC (then the lowest p) is
adopted; the search repeats from its fit until no candidate passes or `max_rounds`
rounds are done. The first round alone bounds the chance of any false finding on a
correctly specified model by alpha (Bonferroni); each later round is reached only
after an adoption.

Candidates are independent refits, run together through the corrections core
(`batch.refit_many`: a queue over four slots): every built-in candidate of a round uses one extended model
(`variants.extended`) so that all of them, whatever they free, share one compiled
solve.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np

from .._cpu import one_blas_thread
from .._data import for_model
from .._errors import FreeflightError, ParameterError
from .._parameters import split_name
from .._problem import Problem
from .._statistics import variance_inflation
from . import extensions as registry
from .._fit import fit
from .batch import Job, Refit, padded_size, refit_many
from .checks import adequacy, residual_checks
from .findings import RIVAL_MARGIN, Diagnosis, Finding
from .stats import f_sf
from .terms import Complement, TermLibrary, screen
from .variants import extended

library = TermLibrary()

#: Folds of the held-out validation, and the fewest measured stations per flight and
#: channel for it to be computed.
HOLDOUT_FOLDS = 5
HOLDOUT_MIN_STATIONS = 3 * HOLDOUT_FOLDS


@dataclasses.dataclass(frozen=True)
class Spec:
    """The choices that define one fit: model and the user-style parameter choices."""

    model: object
    fix: Mapping[str, float]
    per_flight: tuple[str, ...]
    free: tuple[str, ...]
    noise: object = None  # the base fit's `Noise`, its sigmas fixed: every refit weighs the residuals alike
    interpolation: Mapping[str, str] | None = None

    def problem(self, flights, integrator) -> Problem:
        return Problem.build(self.model, flights, fix=dict(self.fix), per_flight=self.per_flight,
                             free=self.free, integrator=integrator, noise=self.noise,
                             interpolation=self.interpolation)

    def extend(self, candidate, model) -> "Spec":
        """This spec with `candidate`'s changes, on `model`."""
        fix, free = dict(self.fix), list(self.free)
        for name in candidate.free:
            base, flight = split_name(name)
            if base not in model.parameters:
                raise ParameterError(f"candidate frees {name!r}, not a parameter of model {model.name!r}")
            released = [key for key in fix if key == name or (flight is None and split_name(key)[0] == base)]
            if not released and base not in model.held:
                raise ParameterError(f"candidate frees {name!r}, which the current fit neither holds nor fixes")
            for key in released:
                del fix[key]
            if base in model.held and name not in free:
                free.append(name)
        fix.update(candidate.fix)
        return Spec(model, fix, self.per_flight + tuple(candidate.per_flight), tuple(free), self.noise,
                    {k: v for k, v in (self.interpolation or {}).items() if k in model.profiles})


def rule_text(alpha: float) -> str:
    return (
        f"A candidate extension is accepted when (1) its refit converged, (2) its nested-model F-test "
        f"p-value is below alpha/m = {alpha:g}/m, m the number of candidates tried in the round "
        f"(Bonferroni), (3) it lowers the BIC (delta_bic < 0) and (4) where the data allow held-out "
        f"validation ({HOLDOUT_FOLDS}-fold over the stations, at least {HOLDOUT_MIN_STATIONS} measured "
        f"stations per flight and channel), it predicts held-out stations better (holdout_gain > 0). "
        f"The accepted candidate with the lowest BIC (then p-value) is adopted and the search repeats "
        f"from the extended fit until no candidate is accepted."
    )


def diagnose(
    model,
    flights,
    *,
    fix: Mapping[str, float] | None = None,
    per_flight: Sequence[str] = (),
    free: Sequence[str] = (),
    guess: Mapping[str, float] | None = None,
    extensions: Sequence | None = None,
    alpha: float = 0.01,
    max_rounds: int = 5,
    progress=None,
    integrator=None,
    noise=None,
    interpolation: Mapping[str, str] | None = None,
    max_iterations: int | None = None,
    terms: Sequence | None = (),
) -> Diagnosis:
    """Fit `model`, check its residuals, and extend it where the data demand it.

    **Arguments:**

    - `model`, `flights`, `fix`, `per_flight`, `free`, `guess`, `integrator`,
      `noise`, `interpolation`, `max_iterations`: as for `freeflight.fit`; they
      define the base fit (`max_iterations`: its budget; the refits keep the policy's).
      Every refit weighs the residuals by the base fit's noise (per-channel sigmas
      estimated once, by the base fit), so their sums of squares compare.
    - `extensions`: names or `Extension` objects to try (default: every registered
      extension that applies, see `freeflight.extensions.names()`, and the term
      library; name ``"term"`` among them to keep the library with a chosen list).
    - `alpha`: family-wise significance level of each round (Bonferroni over its
      candidates) and of the residual checks.
    - `max_rounds`: most extensions adopted one after another.
    - `terms`: `freeflight.Term` objects added to the built-in term library
      (`freeflight._diagnose.terms`), which is screened by the score test in every
      round whose current fit's residual checks flag structure; its best terms then
      compete with the registered candidates. None: no library.
    - `progress`: optional ``progress(done, total, label)``, called on the host after
      the base fit (round 0, total 1) and after the refits of each round.

    **Returns:** a `Diagnosis` (base fit, residual checks, accepted findings, every
    candidate tried, final fit, the rule). A candidate whose refit fails is reported
    as failed and never accepted.

    Raises `DataError`/`ParameterError` for unusable input, and `FitError` when the
    given model itself cannot be fitted (its starting values do not integrate).
    """
    from .. import models

    if not 0 < alpha < 1:
        raise ValueError(f"diagnose: alpha = {alpha} must lie between 0 and 1")
    model = models.get(model)
    flights = for_model(model, flights)
    chosen = tuple(registry.get(e) for e in (registry.names() if extensions is None else extensions)
                   if e != library.name)
    # The term library runs with the default extensions, or when "term" is named.
    library_on = terms is not None and (extensions is None or library.name in extensions)
    with one_blas_thread():  # freeflight._cpu
        # The base fit is `fit`'s own: the same start, solvers and policy.
        base = fit(model, flights, fix=dict(fix or {}), per_flight=tuple(per_flight), free=tuple(free), guess=guess,
                   integrator=integrator, noise=noise, interpolation=interpolation,
                   **({} if max_iterations is None else {"max_iterations": max_iterations}))
        problem = base.problem
        spec = Spec(model, dict(fix or {}), tuple(per_flight), tuple(free), problem.noise.fixed(problem.noise.sigma),
                    problem.interpolation)
        integrator = problem.integrator
        # One padded width for every refit of the diagnosis: room for two more unknowns.
        width = padded_size(len(problem.free) + 2)
        base_refit = Refit(base, base.residual_vector, np.asarray(base.jacobian))
        _report(progress, 1, 1, f"fit of {model.name}")
        checks = residual_checks(base, alpha)
        usable = tuple(e for e in chosen if _applies(e, problem))
        folds = _Folds.of(problem)
        notes = []
        if folds is None:
            notes.append(f"data too short for held-out validation (fewer than {HOLDOUT_MIN_STATIONS} measured "
                         "stations in some flight and channel): candidates were judged by the in-sample rule only")
        if not base.converged:
            notes.append(f"the fit of the given model did not converge ({base.status}): no extension is accepted "
                         "from an unconverged fit; improve the starting values")

        current_spec, current = spec, base_refit
        current_checks = checks  # the residual checks of `current` (None: not made yet)
        rounds, findings = [], []
        for round_index in range(1, max_rounds + 1):
            if not current.ok:
                break
            # Where the current fit's checks flag structure, or its residuals are colored
            # (smooth model error looks like colored noise to the checks), the term
            # library's best terms (score test) compete with the registered candidates.
            if current_checks is None:
                current_checks = residual_checks(current.result, alpha)
            structured = (any(c.flagged for c in current_checks)
                          or any(o > 0 for o, _ in current.result.residual_model.values()))
            proposals, screened = [], 0
            if library_on and structured:
                found, screened = screen(current_spec, current.result, flights, integrator, terms)
                proposals = [(library, c) for _, c in found]
            tried = _round(usable, current_spec, current, flights, integrator, folds, alpha, progress, round_index,
                           notes, width, checks, extra=proposals, screened=screened if proposals else 0)
            if not tried:
                break
            rounds.append(tuple(finding for finding, _, _ in tried))
            accepted = [(f, s, r) for f, s, r in tried if f.accepted]
            if not accepted:
                break
            finding, current_spec, current = accepted[0]
            current_checks = None
            findings.append(finding)
        remaining = adequacy(current.result, alpha, current_checks) if current.ok else ()
        return Diagnosis(base=base, final=current.result, findings=tuple(findings), candidates=tuple(rounds),
                         checks=checks, rule=rule_text(alpha), alpha=alpha, notes=tuple(dict.fromkeys(notes)),
                         remaining=remaining)


def _report(progress, done, total, label):
    if progress is not None:
        progress(done, total, label)


def _applies(extension, problem) -> bool:
    try:
        return bool(extension.applies(problem))
    except Exception:  # a user's extension must not stop a diagnosis; it simply does not apply
        return False


def _round(usable, spec, current, flights, integrator, folds, alpha, progress, round_index, notes, width, checks,
           extra=(), screened=0):
    """Try every candidate of every extension from `current` (and the `extra`
    ``(extension, candidate)`` pairs, the term library's, chosen among `screened`
    terms: they count in the Bonferroni correction); returns ``[(finding, spec,
    refit)]``, accepted ones first (best first)."""
    before = current.result
    proposals = list(extra)  # (extension, candidate)
    for extension in usable:
        try:
            for candidate in extension.candidates(before) or ():
                proposals.append((extension, candidate))
        except Exception as error:  # a misbehaving extension is reported, never fatal
            notes.append(f"extension {extension.name!r} failed to propose candidates: {error}")
    if not proposals:
        return []
    proposals, set_aside = _screened(proposals, before)
    if set_aside:
        notes.append(f"round {round_index}: {set_aside + ONE_FLIGHT_REFITS} one-flight candidates (a flight's own "
                     f"value of a shared coefficient) ranked by their score at the current fit; the "
                     f"{ONE_FLIGHT_REFITS} most significant were refitted, and the correction for multiple "
                     f"tests counts all {set_aside + ONE_FLIGHT_REFITS}")
    # Candidates that keep the model run on its extended model (identical at null), so
    # that every candidate of the round shares one compiled solve.
    home = extended(spec.model)
    jobs, prepared = [], []
    for extension, candidate in proposals:
        model = candidate.model if candidate.model is not None else home
        try:
            new_spec = spec.extend(candidate, model)
            problem = new_spec.problem(flights, integrator)
            start = _candidate_start(problem, before, candidate)
        except FreeflightError as error:
            prepared.append((extension, candidate, None, None, f"could not be set up: {error}"))
            continue
        prepared.append((extension, candidate, new_spec, len(jobs), dict(zip(problem.layout.free, map(float, start)))))
        jobs.append(Job(problem, start, label=candidate.label or extension.name, width=width))
    total = len(prepared)
    done = [0]

    def advance(label):
        done[0] += 1
        _report(progress, done[0], total, f"round {round_index}: {label}")

    refits = refit_many(jobs, progress=advance)
    for _ in range(total - len(jobs)):
        advance("not set up")
    # Bonferroni: the registered candidates among themselves, as without the library;
    # the library's refits over every term screened (so a round's family-wise level
    # is at most alpha for each of the two).
    from_library = sum(1 for extension, *_ in prepared if extension is library)
    registered = sum(candidate.screened for extension, candidate, *_ in prepared if extension is not library)
    m_registered, m_library = max(registered, 1) + set_aside, from_library + screened
    results = []
    for extension, candidate, new_spec, index, null in prepared:
        refit = refits[index] if index is not None else Refit(None, error=null)
        finding = _judge(extension, candidate, current, refit, m=m_library if extension is library else m_registered,
                         alpha=alpha, folds=folds, null=null if index is not None else {})
        results.append((finding, new_spec, refit))
    results = _registered_first(results)
    eligible = [item for item in results if item[0].accepted]
    if eligible:
        best = min(eligible, key=lambda item: (item[0].delta_bic, item[0].p_value))
        runner_up = ("passed the rule but another candidate was better",)
        results = [(dataclasses.replace(f, accepted=f is best[0],
                                        notes=f.notes + (runner_up if f.accepted and f is not best[0] else ())),
                    s, r) for f, s, r in results]
        index = next(i for i, item in enumerate(results) if item[0].accepted)
        results[index] = (_attributed(results[index][0], [f for f, _, _ in results], checks),) + results[index][1:]
    # Accepted first, then by p-value (failed refits last), for the reader of the table.
    results.sort(key=lambda item: (not item[0].accepted, math.isnan(item[0].p_value), item[0].p_value))
    return results


#: One-flight candidates (one flight's own value of a shared coefficient: two for each
#: flight of a pitch-cubic fit) refitted in a round at most; where there are more (more
#: than 8 flights), those of largest score statistic at the current fit (`_screened`).
#: Each refit of a many-flight fit is a fit of every flight; without the screen a
#: round's cost grew with the square of the flights.
ONE_FLIGHT_REFITS = 16


def _one_flight(candidate, columns: Mapping[str, int], flights: Mapping[str, int]) -> tuple[int, int] | None:
    """``(column, flight)`` of a candidate that only gives one flight its own value
    of a free shared unknown (``per_flight=("C3[run582]",)``), else None; `columns`
    and `flights` index the current fit's free names and flights."""
    if candidate.model is not None or candidate.free or candidate.fix or len(candidate.per_flight) != 1:
        return None
    try:
        base, flight = split_name(candidate.per_flight[0])
    except ParameterError:
        return None
    if flight not in flights or base not in columns:
        return None
    return columns[base], flights[flight]


def _screened(proposals, before):
    """`proposals` ``[(extension, candidate)]`` with the one-flight candidates
    (`_one_flight`) cut to the `ONE_FLIGHT_REFITS` of largest score statistic where
    there are more, and how many were set aside.

    The candidate's column at the current fit is its coefficient's column of the
    Jacobian J on the flight's rows alone (it spans what the extended fit spans); its
    score statistic against J (`terms.Complement`, independent noise, as the term
    library's screen; the common variance does not change the order) needs no
    refit. The rule then judges the refits; the Bonferroni count includes every
    candidate set aside."""
    columns = {name: i for i, name in enumerate(before.free)}
    flights = {name: f for f, name in enumerate(before.flights.names)}
    one = [(i, where) for i, (_, candidate) in enumerate(proposals)
           if (where := _one_flight(candidate, columns, flights)) is not None]
    if len(one) <= ONE_FLIGHT_REFITS:
        return proposals, 0
    jacobian, residuals = np.asarray(before.jacobian), np.asarray(before.residual_vector).ravel()
    rows = jacobian.shape[0] // len(before.flights)  # the residual vector runs flights x stations x channels
    complement = Complement(jacobian)
    statistics = []
    for _, (column, flight) in one:
        where = slice(flight * rows, (flight + 1) * rows)
        statistic = complement.score(jacobian[where, column], residuals[where], where)
        statistics.append(0.0 if statistic is None else statistic)
    order = np.argsort(statistics, kind="stable")[::-1]
    dropped = {one[k][0] for k in order[ONE_FLIGHT_REFITS:]}
    return [p for i, p in enumerate(proposals) if i not in dropped], len(dropped)


#: Fits whose sums of squares agree to this (relative) are the same fit (the data
#: cannot tell them apart: n x 1e-4 in BIC).
SAME_FIT = 1e-4


def _registered_first(results):
    """`results` with every library term that reaches the same fit as a registered
    candidate of the round (``alpha'' ~ alpha^3`` is pitch-cubic's C4) set aside:
    the registered one carries the physical sentence."""
    registered = [f.after.ssr for f, _, _ in results if f.effect != library.name and f.after is not None]
    out = []
    for f, spec, refit in results:
        if f.effect == library.name and f.after is not None and any(
                abs(f.after.ssr - other) <= SAME_FIT * max(other, 1e-300) for other in registered):
            f = dataclasses.replace(f, accepted=False, notes=f.notes + (
                "the same fit as a registered candidate of this round, reported under its name",))
        out.append((f, spec, refit))
    return out


def _same_as_registered(finding) -> bool:
    return any(n.startswith("the same fit as a registered candidate") for n in finding.notes)


def _attributed(finding, tried, checks) -> Finding:
    """The adopted `finding` with what a reviewer asks next: its rivals (candidates
    of the round whose BIC came within `RIVAL_MARGIN`: the data do not decide
    between them), the shared unknowns it moved by more than a standard error, and
    whether it moves a flight that the base fit's checks cleared while they flagged
    another."""
    close = [f for f in tried if f is not finding and f.after is not None and f.converged
             and not _same_as_registered(f) and math.isfinite(f.delta_bic)
             and f.delta_bic - finding.delta_bic < RIVAL_MARGIN]
    rivals = tuple(f.label for f in close)
    before, after = finding.before, finding.after
    moved = {}
    flights = set(before.flights.names)
    for name in before.free if finding.target in flights else ():  # a per-flight extension
        old = before.parameters[name]
        if old.flight is None and name in after.parameters and old.stderr:
            shift = (after.parameters[name].value - old.value) / old.stderr
            if abs(shift) > 1.0:
                moved[name] = float(shift)
    cause, notes = finding.cause, list(finding.notes)
    if rivals:
        cause += (f"; but the data do not tell it from {', '.join(rivals)} (BIC within {RIVAL_MARGIN:g}): "
                  "the cause is not determined")
    physical = [f for f in close if f.effect != library.name]
    if finding.effect == library.name and physical:  # a term near a registered effect: its physical reading
        cause += f"; read physically, as the registered {physical[0].label}: {physical[0].cause}"
    if moved:
        cause += "; it moves the shared " + ", ".join(f"{n} by {v:+.1f} standard errors" for n, v in moved.items())
    flagged = {c.flight for c in checks if c.flagged}
    if finding.target in flights and flagged and finding.target not in flagged:
        notes.append(f"it changes {finding.target}, which the base fit's residual checks cleared; they flagged "
                     f"{', '.join(sorted(flagged))}")
        cause += f" (the residual checks flagged {', '.join(sorted(flagged))}, not {finding.target})"
    return dataclasses.replace(finding, rivals=rivals, moved=moved, cause=cause, notes=tuple(notes))


def _candidate_start(problem, before, candidate):
    """Values that reproduce the current fit: every unknown at its current value, a
    flight's new own value at the shared one, new coefficients at the guess, held
    value or 0."""
    layout = problem.layout
    values = []
    for name in layout.free:
        base, flight = layout.base[name], layout.flight[name]
        if name in candidate.guess:
            value = candidate.guess[name]
        elif base in candidate.guess and flight is None:
            value = candidate.guess[base]
        elif name in before.parameters:
            value = before.parameters[name].value
        elif base in before.model.parameters:
            used = [flight] if flight is not None else list(before.flights.names)
            value = float(np.mean([before.values_of(f)[base] for f in used]))
        else:
            value = problem.model.held.get(base, 0.0)
        values.append(float(value))
    return np.array(values)


class _Folds:
    """The held-out validation's folds of one problem, by margin (see `at`)."""

    def __init__(self, mask):
        self.mask = mask
        self._at, self._errors = {}, {}

    @classmethod
    def of(cls, problem):
        """The folds of `problem`, or None if some flight and channel is too short."""
        mask = np.asarray(problem.data.mask) > 0
        return None if mask.sum(axis=1).min() < HOLDOUT_MIN_STATIONS else cls(mask)

    def at(self, margin: int):
        """``[(train, held)]`` boolean masks of the residual vector, one pair per fold.

        Contiguous blocks: fold j holds out the j-th fifth of each flight's measured
        stations of a channel. With a `margin` (in stations), the stations that close
        to a held-out block are left out of its training set too (h-block
        cross-validation: Burman, Chow & Nolan 1994), so that correlated training
        noise does not carry the held-out noise."""
        if margin not in self._at:
            mask = self.mask
            rank = np.cumsum(mask, axis=1) - 1
            fold = np.where(mask, rank * HOLDOUT_FOLDS // np.maximum(mask.sum(axis=1, keepdims=True), 1), -1)
            out = []
            for j in range(HOLDOUT_FOLDS):
                held = mask & (fold == j)
                first = np.min(np.where(held, rank, rank.shape[1]), axis=1, keepdims=True)
                last = np.max(np.where(held, rank, -1), axis=1, keepdims=True)
                near = (rank >= first - margin) & (rank <= last + margin)
                out.append(((mask & ~held & ~near).ravel(), held.ravel()))
            self._at[margin] = out
        return self._at[margin]

    def error(self, refit, margin: int):
        """`_holdout_error` of `refit` at `margin`, kept for `refit` (the current fit
        of a round, judged against every candidate)."""
        key = (id(refit), margin)
        if key not in self._errors:
            self._errors[key] = (refit, _holdout_error(refit, self.at(margin)))
        return self._errors[key][1]


def correlation_length(correlation) -> int:
    """The largest lag (in stations) at which some channel's residual autocorrelation
    is 0.1 or more: 0 for white residuals."""
    longest = 0
    for values in correlation.values():
        values = np.abs(np.asarray(values, dtype=float))
        below = np.flatnonzero(values[1:] < 0.1)
        longest = max(longest, int(below[0]) if below.size else values.size - 1)
    return longest


def _holdout_error(refit, folds):
    """Squared prediction error on held-out stations, summed over the folds; each
    training fit is one Gauss-Newton correction from the full-data solution. None when
    it cannot be computed (no Jacobian, or a training set that does not determine
    every unknown)."""
    if folds is None or refit.residuals is None or refit.jacobian is None:
        return None
    residuals, jacobian = np.asarray(refit.residuals), np.asarray(refit.jacobian)
    total = 0.0
    for train, held in folds:
        if not held.any():
            continue
        design = jacobian[train]
        norms = np.linalg.norm(design, axis=0)
        if design.shape[0] <= design.shape[1] or np.any(norms == 0):
            return None
        scaled = design / norms
        step, _, rank, singular = np.linalg.lstsq(scaled, -residuals[train], rcond=None)
        if rank < design.shape[1] or singular[-1] < 1e-10 * singular[0]:
            return None
        predicted = residuals[held] + jacobian[held] @ (step / norms)
        total += float(predicted @ predicted)
    return total


def _judge(extension, candidate, current, refit, *, m, alpha, folds, null) -> Finding:
    before = current.result
    effect = extension.name
    label = candidate.label or effect
    nan = math.nan
    if refit.result is None:
        return Finding(effect, candidate.target, {}, before.sd, nan, nan, nan, None, False,
                       f"the refit failed ({refit.error}); not accepted", before, None, False, label,
                       (refit.error,))
    after = refit.result
    added = registry.added_names(before, after)
    parameters = {n: {"value": after.parameters[n].value, "stderr": after.parameters[n].stderr} for n in added}
    k = after.n_free - before.n_free
    dof = after.n_observations - after.n_free
    notes = []
    p_value, delta_bic = nan, nan
    if k <= 0 or dof <= 0:
        notes.append("adds no unknowns to the current fit" if k <= 0 else "no degrees of freedom left")
    else:
        p_value, delta_bic, inflation = _nested_test(before, after, added, null, k)
        if inflation is None:
            notes.append("an added unknown has no standard error (undetermined): no test")
        elif inflation > 1.0 + 1e-9:
            notes.append(f"colored residuals: the F statistic and the likelihood part of delta BIC divided by "
                         f"{inflation:.3g}, the variance inflation of the added unknowns")
    # The margin of the held-out blocks is the extended fit's correlation length: a
    # candidate that explains the structure leaves white residuals (margin 0); on
    # colored noise both fits keep their correlation and the margin keeps it out.
    margin = correlation_length(after.residual_correlation) if refit.ok else 0
    after_error = folds.error(refit, margin) if (refit.ok and folds is not None) else None
    before_error = folds.error(current, margin) if folds is not None else None
    gain = None
    if before_error is not None and after_error is not None and before_error > 0:
        gain = 1.0 - after_error / before_error
    elif folds is not None and refit.ok:
        notes.append("held-out validation could not be computed (a training fold does not determine every "
                     "unknown): judged in-sample")
    if folds is None:
        notes.append("data too short for held-out validation: judged by the in-sample rule")
    bound = alpha / m
    passes = {
        "converged": refit.ok,
        "significant": math.isfinite(p_value) and p_value < bound,
        "bic": math.isfinite(delta_bic) and delta_bic < 0 or delta_bic == -math.inf,
        "holdout": gain is None or gain > 0,
    }
    if not refit.ok:
        notes.append(f"refit did not converge ({after.status}{'; ' + refit.error if refit.error else ''})")
    if math.isfinite(p_value):
        notes.append(f"F-test p = {p_value:.3g} {'<' if passes['significant'] else '>='} alpha/m = {bound:.3g}")
    if math.isfinite(delta_bic):
        notes.append(f"delta BIC = {delta_bic:.3g}")
    if gain is not None:
        notes.append(f"holdout gain = {gain:.3g}")
    accepted = all(passes.values())
    try:
        cause = str(extension.describe(before, after, candidate.target))
    except Exception as error:  # a describe bug must not lose the finding: the generic sentence
        cause = f"{registry.Extension.describe(extension, before, after, candidate.target)} ({label})"
        notes.append(f"describe failed: {error}")
    if not refit.ok:
        cause = f"{cause} (refit did not converge: not accepted)"
    return Finding(effect, candidate.target, parameters, before.sd, after.sd, p_value, delta_bic, gain, accepted,
                   cause, before, after, after.converged, label, tuple(notes))


def _nested_test(before, after, added, null, k):
    """``(p, delta_bic, inflation)`` of extending `before` to `after` by the unknowns
    `added` (`null`: their values that reproduce `before`).

    The nested-model F-test and the BIC difference of independent noise, corrected
    for colored residuals: the F statistic and the likelihood part of the BIC
    difference are divided by ``inflation = W_white / W``, the ratio of the Wald
    statistics of the added unknowns with the white-noise covariance and with the
    fit's covariance, which allows for the residuals' correlation (`wald_statistics`;
    1 for white residuals, where nothing changes). The F-test's denominator degrees
    of freedom are ``n - p`` of `after`, at most its Satterthwaite degrees of freedom
    and its `effective_observations` less its unknowns. ``inflation`` None: an added
    unknown has no standard error, and p is NaN."""
    statistics = wald_statistics(after, added, null)
    if statistics is None:
        return math.nan, math.nan, None
    colored, white, dof = statistics
    usable = math.isfinite(colored) and math.isfinite(white) and colored > 0 and white > 0
    inflation = max(white / colored, 1.0) if usable else 1.0  # exact data: nothing to inflate
    n_dof = after.n_observations - after.n_free
    statistic = _f_statistic(before.ssr, after.ssr, k, n_dof) / inflation
    p = f_sf(statistic, k, max(min(dof, n_dof), 1.0)) if math.isfinite(statistic) else 0.0
    try:
        likelihood = after.bic - before.bic - k * math.log(after.n_observations)
        delta_bic = likelihood / inflation + k * math.log(after.n_observations)
    except ValueError:  # log of a zero sum of squares: exact data
        delta_bic = -math.inf if after.ssr < before.ssr else math.inf
    return p, delta_bic, inflation


def wald_statistics(after, added, null) -> tuple[float, float, float]:
    """``(W, W_white, nu)``: the Wald statistics of the contrasts that the unknowns
    `added` take their null values, on the extended fit `after`, with its covariance
    (which allows for colored residuals) and with the white-noise one, and the
    degrees of freedom of its variances (the smallest Satterthwaite ones of the
    unknowns involved, at most `effective_observations` less the unknowns).

    An added per-flight value whose shared value `after` still fits is tested
    against it (``C3[run582] - C3``); any other against `null`. ``W = d^T (R C
    R^T)^-1 d`` for the k contrasts d. NaN where an unknown involved has no standard
    error (None then); W NaN where the covariance of the contrasts is singular
    (exact data)."""
    free = list(after.free)
    rows, values, involved = [], [], []
    for name in added:
        row = np.zeros(len(free))
        row[free.index(name)] = 1.0
        value = after.parameters[name].value - null.get(name, 0.0)
        base, flight = split_name(name)
        involved.append(name)
        if flight is not None and base in free:
            row[free.index(base)] -= 1.0
            value = after.parameters[name].value - after.parameters[base].value
            involved.append(base)
        rows.append(row)
        values.append(value)
    parameters = [after.parameters[n] for n in involved]
    if not rows or any(p.stderr is None or not math.isfinite(p.stderr) for p in parameters):
        return None
    contrast, d = np.array(rows), np.array(values)
    jacobian = np.asarray(after.jacobian)
    noise = after.sd**2 if after.problem.noise.estimated else 1.0
    white = noise * np.linalg.pinv(jacobian.T @ jacobian)
    out = []
    for covariance in (np.asarray(after.covariance), white):
        try:
            out.append(float(d @ np.linalg.solve(contrast @ covariance @ contrast.T, d)))
        except np.linalg.LinAlgError:
            out.append(math.nan)
    dof = min(p.stderr_dof or (after.n_observations - after.n_free) for p in parameters)
    return out[0], out[1], min(dof, effective_observations(after) - after.n_free)


def effective_observations(result) -> float:
    """The number of measured values `result` fits, divided by the variance
    inflation of a mean of its most correlated channel's residuals (``1 + 2 sum_k
    rho_k``; AR(1) of lag-1 correlation 0.9: 19): how many independent values the
    data are worth. The Wald test's degrees of freedom never exceed it minus the
    unknowns: Satterthwaite's, from the spread of the residual model's estimates
    alone, were measured to give 5% false findings on AR(1) 0.9 null data."""
    inflation = max([1.0] + [variance_inflation(values) for values in result.residual_correlation.values()])
    return result.n_observations / inflation


def _f_statistic(ssr0, ssr1, k, dof) -> float:
    """The nested-model F statistic (inf for a zero sum of squares after)."""
    if ssr1 <= 0:
        return math.inf if ssr0 > 0 else 0.0
    return max(ssr0 - ssr1, 0.0) / k / (ssr1 / dof)
