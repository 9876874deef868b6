"""Profile-likelihood intervals of one free unknown (Bates & Watts 1988, ch. 6).

The linear intervals of a fit, ``value ± t stderr``, assume the model is linear in
its unknowns near the minimum. The *profile* of an unknown theta_i drops that
assumption: theta_i is held at each value v of a grid and every other free unknown
is refitted, giving the least sum of squares S(v) with theta_i = v. Bates & Watts'
profile t statistic is::

    tau(v) = sign(v - value) * sqrt((S(v) - S_min) / s2) * stderr_white / stderr

with S_min the fit's minimised (weighted) sum of squares (`FitResult.ssr`), ``s2 =
sd^2`` when the fit estimates the noise (``"common"``, ``"per-channel"``: the
residuals' variance about the minimum) and 1 for known sigmas (chi-square units).
For a linear model tau(v) is the straight line ``(v - value) / stderr``; its bends
show the nonlinearity. The interval at `level` is where ``|tau| = t_{dof, (1 +
level) / 2}`` (Student's t, ``dof = n_observations - n_free``): the likelihood-ratio
interval with the t quantile of the linear one (so that a linear model gives exactly
the linear interval).

**Autocorrelated residuals.** S is the white-noise likelihood, whose curvature
gives the white-noise standard error (``stderr_white``). Where the fit found the
residuals correlated along the stations (`freeflight._statistics`), its ``stderr``
allows for that correlation instead (usually larger: the white-noise profile is then
too narrow), so tau is multiplied by ``stderr_white / stderr`` of the unknown (1 for
white residuals): the profile interval is widened (or narrowed) by the same factor
as the linear one, keeping its shape.

**Weights.** Every refit weighs the residuals by the full fit's sigmas (its noise
model with the sigmas it ended with, no longer re-estimated), so its S compares with
S_min.

**How the refits run.** Every refit of a grid (and of many grids: `profiles`) is
a member of one queue through the differential corrections (`solve_all`: the
queues, padding, solvers and retries of `freeflight._diagnose.batch.refit_many`):
problems with the same model, integrator and shapes share one compiled program, so
a profile costs its refits' arithmetic, not a compilation per point. A refit starts
at the linear prediction of the constrained minimum, ``theta_hat + H^-1[:, i] /
H^-1[i, i] * (v - value)`` (H = J^T J of the fit's weighted Jacobian; the exact
constrained minimiser of a linear model). The grid is extended on a side where
|tau| has not reached the 99% level (`REACH_LEVEL`), at most `EXTENSIONS` times,
each extension doubling the reach on that side, one more batched call for all
profiles, its refits starting from the outermost converged refit of their side.

Conventions: values and standard errors are in the unknown's unit
(`Parameter.unit`); ``tau`` is dimensionless (standard errors of the linear
approximation, where the model is linear); ``ssr`` in the units of `FitResult.ssr`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence

import numpy as np

from . import _corrections
from . import _policy as policy
from ._errors import FreeflightError, ParameterError
from ._parameters import Layout
from ._text import number

__all__ = ["Profile", "interval", "profile", "profiles"]

#: How often the grid may be extended on a side where tau stays below `REACH_LEVEL`.
EXTENSIONS = 2
#: The grid is extended on a side until |tau| reaches the t quantile of this level.
REACH_LEVEL = 0.99
#: A refit whose sum of squares is below the fit's by more than this many ``s2``
#: means that the fit was not at its minimum (noted; tau is 0 there).
LOWER_TOLERANCE = 1e-4


@dataclasses.dataclass(frozen=True, eq=False)
class Profile:
    """The profile of one free unknown of a fit (`profile` computes one).

    - `name`: the resolved name (``"C3"``, ``"alpha0[run575]"``); `unit` its unit.
    - `estimate`, `stderr`: the fit's value and standard error of it.
    - `values`: the grid ``(k,)``, increasing (the extensions included).
    - `ssr`: the least sum of squares with `name` held at each value (NaN where the
      refit did not converge).
    - `tau`: the profile t statistic there (NaN where the refit did not converge).
    - `converged`: whether each refit converged (``(k,)`` bool).
    - `ssr_min`: the fit's sum of squares; `s2`: the variance tau is scaled by
      (``sd^2`` when the noise is estimated, 1 for known sigmas); `scale`:
      ``stderr_white / stderr`` (1 for white residuals); `dof`: ``n - p``.
    - `reach`: ``(lowest, highest)`` tau of a converged refit below and above the
      estimate: an interval whose t quantile is beyond one of them is open on that
      side (`interval` gives ``-inf``/``+inf`` there).
    - `free`: the fit's free unknowns; `trace`: ``(k, len(free))`` their values at
      each grid point's refit (the profile trace; column `name` is the grid, NaN
      rows where the refit did not converge).
    - `errors`: one line per refit that did not converge: ``"C3 = 0.0284966 (the
      starting values do not integrate)"``.
    - `notes`: what else to know (open sides, a lower sum of squares found, a fit
      that had not converged).
    """

    name: str
    unit: str
    estimate: float
    stderr: float
    values: np.ndarray
    ssr: np.ndarray
    tau: np.ndarray
    converged: np.ndarray
    ssr_min: float
    s2: float
    scale: float
    dof: int
    reach: tuple[float, float]
    free: tuple[str, ...] = ()
    trace: np.ndarray | None = None
    errors: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def linear(self, values=None) -> np.ndarray:
        """The linear approximation of tau, ``(v - estimate) / stderr``, at `values`
        (default: the grid)."""
        v = self.values if values is None else np.asarray(values, dtype=float)
        return (v - self.estimate) / self.stderr

    def critical(self, level: float = 0.95) -> float:
        """``t_{dof, (1 + level) / 2}``: the |tau| that bounds the interval at `level`."""
        _check_level(level)
        return t_quantile(level, self.dof)

    def interval(self, level: float = 0.95) -> tuple[float, float]:
        """The profile interval ``(low, high)`` at `level` (0 < level < 1): where tau
        crosses ``-t`` below and ``+t`` above the estimate, tau interpolated by a
        monotone cubic (PCHIP) through the converged grid points and ``(estimate, 0)``,
        the crossing found between the bracketing points. A side where tau does not
        reach ``t`` within the grid gives ``-inf`` / ``+inf`` (`reach`, `notes`)."""
        t = self.critical(level)
        v, tau = self._points()
        return _crossing(v, tau, self.estimate, -t), _crossing(v, tau, self.estimate, t)

    def linear_interval(self, level: float = 0.95) -> tuple[float, float]:
        """The linear interval ``estimate ± t stderr`` at `level`."""
        half = self.critical(level) * self.stderr
        return self.estimate - half, self.estimate + half

    def _points(self):
        """The converged grid points and ``(estimate, 0)`` (a grid point at the
        estimate itself gives way to it), increasing in the value."""
        keep = self.converged & np.isfinite(self.tau)
        keep &= np.abs(self.values - self.estimate) > 1e-9 * self.stderr
        v = np.append(self.values[keep], self.estimate)
        tau = np.append(self.tau[keep], 0.0)
        order = np.argsort(v)
        return v[order], tau[order]

    def summary(self, levels: Sequence[float] = (0.95,)) -> str:
        """A few Markdown lines: the estimate, the grid, the profile and linear
        intervals at each of `levels`, failed refits and notes."""
        unit = f" {self.unit}" if self.unit else ""
        n, ok = len(self.values), int(np.sum(self.converged))
        span = (np.max(np.abs(self.values - self.estimate)) / self.stderr) if n else math.nan
        lines = [
            f"### Profile of `{self.name}`",
            "",
            f"- estimate {number(self.estimate, 6)} ± {number(self.stderr, 3)}{unit}; {n} grid points out to "
            f"{number(span, 3)} standard errors, {ok} refits converged; tau reaches "
            f"{number(self.reach[0], 3)} below and {number(self.reach[1], 3)} above the estimate"
            + ("" if self.scale == 1.0 else f" (scaled by stderr_white/stderr = {number(self.scale, 3)} for "
                                             "autocorrelated residuals)"),
        ]
        for level in levels:
            low, high = self.interval(level)
            lin_low, lin_high = self.linear_interval(level)
            lines.append(f"- {number(100 * level, 4)}% interval: profile [{_end(low)}, {_end(high)}], "
                         f"linear [{number(lin_low, 6)}, {number(lin_high, 6)}]{unit}")
        if self.errors:
            shown = "; ".join(self.errors[:3]) + (f"; and {len(self.errors) - 3} more" if len(self.errors) > 3 else "")
            lines.append(f"- {len(self.errors)} of {n} refits failed, left out: {shown}")
        lines += [f"- {note}" for note in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def _repr_markdown_(self) -> str:
        return self.summary()

    def __repr__(self) -> str:
        return (f"Profile({self.name!r}, {len(self.values)} points, estimate {number(self.estimate, 6)}, "
                f"stderr {number(self.stderr, 3)})")

    def plot(self, ax=None, level: float = 0.95):
        """tau against the value (converged refits), the linear approximation
        ``(v - estimate) / stderr`` dashed, ``±t`` at `level` as horizontal lines and
        the profile interval's ends as dotted vertical lines; on `ax` (default: the
        axes of a new `matplotlib.figure.Figure`, made without pyplot as the report's
        figures are, so no global matplotlib state changes: save it with
        ``ax.figure.savefig``, or pass ``plt.subplots()[1]`` to show it in a notebook).
        Returns the axes."""
        if ax is None:
            from matplotlib.figure import Figure

            ax = Figure(figsize=(5.5, 4), layout="constrained").subplots()
        keep = self.converged & np.isfinite(self.tau)
        ax.plot(self.values[keep], self.tau[keep], "o-", ms=3, label="profile t")
        grid = np.linspace(np.min(self.values), np.max(self.values), 2) if len(self.values) else []
        ax.plot(grid, self.linear(grid), "--", color="gray", label="linear")
        t = self.critical(level)
        for sign in (-1, 1):
            ax.axhline(sign * t, color="k", lw=0.8, ls=":")
        for end in self.interval(level):
            if math.isfinite(end):
                ax.axvline(end, color="C3", lw=0.8, ls=":")
        ax.axvline(self.estimate, color="gray", lw=0.5)
        unit = f" ({self.unit})" if self.unit else ""
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4), useOffset=False)
        ax.set_xlabel(f"{self.name}{unit}")
        ax.set_ylabel("profile t, tau")
        ax.set_title(f"Profile of {self.name}: {number(100 * level, 4)}% at |tau| = {t:.3g}")
        ax.legend(loc="best", fontsize="small")
        return ax


@dataclasses.dataclass(frozen=True)
class Intervals:
    """Profile intervals of several free unknowns of one fit at `level` (`intervals`
    computes them; the CLI's ``--intervals profile`` and the report show them)."""

    profiles: tuple[Profile, ...]
    level: float = 0.95

    def summary(self) -> str:
        """A Markdown table: estimate, the profile and the linear interval, unit."""
        pct = number(100 * self.level, 4)
        lines = [f"### {pct}% intervals (likelihood profile, Bates & Watts' profile t)", "",
                 "| unknown | estimate | profile low | profile high | linear low | linear high | unit |",
                 "|---|---|---|---|---|---|---|"]
        for p in self.profiles:
            low, high = p.interval(self.level)
            lin_low, lin_high = p.linear_interval(self.level)
            lines.append(f"| {p.name} | {number(p.estimate, 6)} | {_end(low)} | {_end(high)} | {number(lin_low, 6)} | "
                         f"{number(lin_high, 6)} | {p.unit} |")
        notes = [f"- {p.name}: {note}" for p in self.profiles for note in (*p.notes, *p.errors[:1])]
        return "\n".join(lines + ([""] + notes if notes else []))

    def to_dict(self) -> dict:
        out = {}
        for p in self.profiles:
            low, high = p.interval(self.level)
            lin_low, lin_high = p.linear_interval(self.level)
            out[p.name] = {"level": self.level, "method": "profile", "low": low, "high": high,
                           "linear_low": lin_low, "linear_high": lin_high, "points": int(len(p.values)),
                           "failed": int(np.sum(~p.converged))}
        return out

    def figure(self):
        """Every profile side by side (`Profile.plot`), as a matplotlib Figure."""
        from matplotlib.figure import Figure

        n = len(self.profiles)
        columns = min(n, 3)
        rows = -(-n // columns)
        figure = Figure(figsize=(4.2 * columns, 3.4 * rows), layout="constrained", dpi=110)
        axes = np.atleast_1d(figure.subplots(rows, columns)).ravel()
        for ax, p in zip(axes, self.profiles):
            p.plot(ax, self.level)
            ax.title.set_fontsize(9)
        for ax in axes[n:]:
            ax.set_visible(False)
        return figure


def intervals(result, names=None, *, level: float = 0.95, points: int = 21) -> Intervals:
    """`Intervals` of `names` (default: the fit's free coefficients shared by every
    flight, the quantities a report quotes), their profiles in one batched call."""
    _check_level(level)
    if names is None:
        layout = result.problem.layout
        names = [n for n in result.free if layout.flight[n] is None and n in result.model.coefficients]
    return Intervals(tuple(profiles([(result, n) for n in names], points=points)), level)


def profile(result, name: str, *, points: int = 21, span: float = 4.0) -> Profile:
    """The profile of the fit `result` (a `FitResult`) in its free unknown `name`.

    **Arguments:**

    - `result`: the fit.
    - `name`: a resolved free unknown of it (``"C3"``, ``"alpha0[run575]"``:
      `result.free`).
    - `points`: grid points (at least 3) over ``value ± span * stderr``; the grid is
      extended on a side where tau stays below the 99% level (module docstring).
    - `span`: half-width of the grid in standard errors (> 0).

    **Returns:** a `Profile`. Every refit of one grid runs in one batched call of the
    differential corrections (module docstring); a refit that does not converge is
    left out of the profile (NaN) and reported in `Profile.errors`. For a fit whose
    only free unknown is `name` there is nothing to refit: S is evaluated at each
    value.

    Raises `ParameterError` when `name` is not a free unknown of the fit (fixed,
    unknown, a base name standing for several) or has no standard error
    (undetermined), `ValueError` for unusable `points` or `span`.
    """
    return profiles([(result, name)], points=points, span=span)[0]


_profile_of = profile  # for `interval`, whose argument `profile` hides the function


def interval(result, name: str, level: float = 0.95, profile: Profile | None = None) -> tuple[float, float]:
    """The profile-likelihood interval ``(low, high)`` of `name` at `level` (0 < level
    < 1), in the unit of `name`: `Profile.interval` of `profile` (default:
    ``profile(result, name)``, computed here). ``-inf``/``+inf`` where tau does not
    reach the level on that side within the grid. Raises `ParameterError` as
    `profile` does, or when `profile` is of another unknown."""
    _check_level(level)
    if profile is None:
        profile = _profile_of(result, name)
    elif profile.name != name:
        raise ParameterError(f"interval of {name!r}: the profile given is of {profile.name!r}")
    return profile.interval(level)


def profiles(requests: Iterable[tuple[object, str]], *, points: int = 21, span: float = 4.0) -> list[Profile]:
    """The profiles of many ``(result, name)`` pairs (fits and their free unknowns),
    every grid point of every request one member of a single batched call (then one
    per extension round): the problems that share a model, integrator and shapes,
    such as the unknowns of one fit or many fits of like flights, share one compiled
    program. Arguments and errors as `profile` (checked for every request before any
    refit); returns the `Profile`s in the order of `requests`."""
    points, span = _check_grid(points, span)
    plans = [_Plan(result, name) for result, name in requests]
    offsets = span * np.linspace(-1.0, 1.0, points)
    for plan in plans:
        plan.add(plan.value + plan.stderr * offsets)
    for round_index in range(EXTENSIONS + 1):
        jobs, owners = [], []
        for plan in plans:
            for job in plan.jobs():
                jobs.append(job)
                owners.append(plan)
        for plan, point in zip(owners, solve_all(jobs)):
            plan.record(point)
        if round_index < EXTENSIONS:
            for plan in plans:
                plan.extend(points)
    return [plan.profile() for plan in plans]


# -- the refits ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Point:
    """The outcome of one refit: the free values (of the refit's problem) and the
    sum of squares at its solution, its status (`freeflight._corrections.STATUS`, or
    ``"evaluated"`` where nothing was left to refit) and why it failed."""

    theta: np.ndarray | None
    ssr: float
    status: str
    error: str = ""
    ran: bool = True  # it ran (a retry by the next solver may help)

    @property
    def ok(self) -> bool:
        return self.status in ("converged", "evaluated") and math.isfinite(self.ssr)


def solve_all(jobs) -> list[Point]:
    """Solve every `Job` (`freeflight._diagnose.batch.Job`: a problem and its start)
    through the differential corrections, as `batch.refit_many` does (the jobs that
    share a model, integrator and shapes in one compiled program, padded alike;
    `policy.AUTO`'s solvers, each further one retrying the members that ran and did
    not converge), but read the outcome rows directly: a profile needs the sum of
    squares and the solution, and assembling a `FitResult` (its statistics, the
    residuals' autoregressive model) costs 3x the refit itself. A job with no free
    unknown is evaluated (its sum of squares at the fixed values). Never raises for
    one job's sake; the `Point`s in the order of `jobs`."""
    from ._diagnose import batch  # not at the top: the diagnosis imports the results, which may import this

    points: list[Point | None] = [None] * len(jobs)
    groups: dict = {}
    for index, job in enumerate(jobs):
        if len(job.start) == 0:
            ssr = job.problem._ssr(np.zeros(0))
            points[index] = Point(np.zeros(0), ssr, "evaluated" if math.isfinite(ssr) else "failed",
                                  "" if math.isfinite(ssr) else "the motion does not integrate")
            continue
        groups.setdefault(batch._shape_key(job), []).append(index)
    for indices in groups.values():
        pending = indices
        for solver in policy.AUTO:
            if not pending:
                break
            try:
                outcomes = batch.solve_outcomes(jobs, pending, solver)
            except (FreeflightError, ArithmeticError, ValueError, RuntimeError) as error:
                for i in pending:
                    points[i] = points[i] or Point(None, math.nan, "failed", f"solve failed: {error}", ran=False)
                break
            for i in pending:
                point = _point(len(jobs[i].start), outcomes[i], solver)
                if points[i] is None or point.ok:
                    points[i] = point
                else:  # the first attempt is kept, with the retry's outcome
                    points[i] = dataclasses.replace(points[i], error=f"{_why(points[i])}; {solver} retry: "
                                                                     f"{_why(point)}")
            pending = [i for i in pending if not points[i].ok and points[i].ran]
    return points


def _point(p: int, outcome, solver: str) -> Point:
    """The `Point` of one outcome row (the padding dropped)."""
    status = _corrections.outcome_status(outcome)
    if status == "start-failed":
        return Point(None, math.nan, status, "the starting values do not integrate", ran=False)
    if status == "integration-failed":
        return Point(None, math.nan, status, "the final point did not integrate")
    theta = np.asarray(outcome.theta, dtype=float)[:p]
    with np.errstate(over="ignore"):  # an overflowing sum is no minimum (`Point.ok`)
        ssr = float(np.sum(np.asarray(outcome.residuals, dtype=float) ** 2))
    return Point(theta, ssr, status, "" if status == "converged" else f"{solver}: {status}")


def _why(point: Point) -> str:
    return point.error or point.status


# -- the work of one profile -------------------------------------------------------------


class _Plan:
    """The grid of one profile, its refits' problems and starts, and what came back."""

    def __init__(self, result, name):
        self.result, self.name = result, check_name(result, name)
        parameter = result.parameters[name]
        self.index = result.free.index(name)
        self.value, self.stderr = float(parameter.value), float(parameter.stderr)
        white = parameter.stderr_white
        self.scale = float(white / parameter.stderr) if white and parameter.stderr else 1.0
        self.s2 = float(result.sd) ** 2 if result.problem.noise.estimated else 1.0
        self.dof = parameter.stderr_dof or max(result.n_observations - result.n_free, 1)
        self.direction = _direction(result, self.index)
        self.held = _held_problem(result.problem, name)
        self.values: list[float] = []
        self.points: list[Point | None] = []
        self.queued: list[int] = []
        self.order: list[int] = []
        self.sides = {-1: 0, 1: 0}  # extensions made below and above

    def add(self, values):
        for v in np.asarray(values, dtype=float):
            self.values.append(float(v))
            self.points.append(None)
            self.queued.append(len(self.values) - 1)

    def jobs(self):
        """The `Job`s of the points queued (then handed over, in order)."""
        from ._diagnose.batch import Job

        jobs = [Job(_at(self.held, self.name, self.values[k]), np.delete(self._start(self.values[k]), self.index),
                    label=f"{self.name} = {self.values[k]:.6g}") for k in self.queued]
        self.order, self.queued = list(self.queued), []
        return jobs

    def record(self, point: Point):
        self.points[self.order.pop(0)] = point

    def _start(self, v):
        """The full free vector the refit at `v` starts from: the linear prediction
        from the converged refit on v's side nearest to v inside it (the fit itself
        when there is none)."""
        theta, at = np.asarray(self.result.free_values, dtype=float), self.value
        side = np.sign(v - self.value)
        for u, point in zip(self.values, self.points):
            if (point is not None and point.ok and np.sign(u - self.value) == side
                    and abs(at - self.value) < abs(u - self.value) < abs(v - self.value)):
                theta, at = np.insert(point.theta, self.index, u), u
        return theta + self.direction * (v - at)

    def taus(self):
        ssr = np.array([p.ssr if p is not None and p.ok else np.nan for p in self.points])
        with np.errstate(invalid="ignore"):
            rise = np.clip(ssr - self.result.ssr, 0.0, None)
            tau = np.sign(np.asarray(self.values) - self.value) * np.sqrt(rise / self.s2) * self.scale
        return ssr, tau

    def extend(self, points):
        """Queue more points on each side where tau has not reached the 99% level:
        `points` // 2 (at least 2) more, out to twice the side's reach so far."""
        goal = t_quantile(REACH_LEVEL, self.dof)
        _, tau = self.taus()
        values = np.asarray(self.values)
        count = max(2, (points - 1) // 2)
        for side in (-1, 1):
            on = np.sign(values - self.value) == side
            if np.any(np.abs(tau[on]) >= goal) or self.sides[side] >= EXTENSIONS:
                continue
            reach = np.max(np.abs(values[on] - self.value)) if on.any() else self.stderr
            self.sides[side] += 1
            self.add(self.value + side * reach * (1.0 + np.arange(1, count + 1) / count))

    def profile(self) -> Profile:
        order = np.argsort(self.values, kind="stable")
        values = np.asarray(self.values)[order]
        points = [self.points[k] for k in order]
        ssr, tau = (a[order] for a in self.taus())
        converged = np.array([p is not None and p.ok for p in points], dtype=bool)
        trace = np.full((len(values), self.result.n_free), np.nan)
        for k, (v, p) in enumerate(zip(values, points)):
            if p is not None and p.ok:
                trace[k] = np.insert(p.theta, self.index, v)
        errors = tuple(f"{self.name} = {v:.6g} ({_why(p) if p else 'not run'})"
                       for v, p in zip(values, points) if not (p is not None and p.ok))
        below = tau[converged & (values < self.value)]
        above = tau[converged & (values > self.value)]
        reach = (float(np.min(below)) if below.size else 0.0, float(np.max(above)) if above.size else 0.0)
        notes = []
        if not self.result.converged:
            notes.append(f"the fit did not converge ({self.result.status}): its sum of squares is no minimum, and "
                         "the profile is not meaningful")
        lower = converged & (ssr < self.result.ssr - LOWER_TOLERANCE * self.s2)
        if lower.any():
            k = int(np.argmin(np.where(lower, ssr, np.inf)))
            notes.append(f"the refit at {self.name} = {values[k]:.6g} found a smaller sum of squares than the fit "
                         f"({ssr[k]:.6g} < {self.result.ssr:.6g}): the fit is not at its minimum (tau taken as 0 "
                         "there)")
        goal = t_quantile(REACH_LEVEL, self.dof)
        out = float(np.max(np.abs(values - self.value)) / self.stderr) if len(values) else 0.0
        for side, extreme, word in ((-1, reach[0], "below"), (1, reach[1], "above")):
            if abs(extreme) < goal:
                notes.append(f"tau reaches only {extreme:.3g} {word} the estimate within the grid (out to "
                             f"{out:.3g} standard errors, {self.sides[side]} extension(s)): an interval whose t "
                             f"exceeds {abs(extreme):.3g} is open {word} ({'-inf' if side < 0 else '+inf'})")
        return Profile(self.name, self.result.parameters[self.name].unit, self.value, self.stderr, _readonly(values),
                       _readonly(ssr), _readonly(tau), _readonly(converged, bool), float(self.result.ssr), self.s2,
                       self.scale, self.dof, reach, tuple(self.result.free), _readonly(trace), errors, tuple(notes))


def t_quantile(level: float, dof: int) -> float:
    """``t_{dof, (1 + level) / 2}``."""
    from scipy import stats

    return float(stats.t.ppf(0.5 * (1.0 + level), dof))


def check_name(result, name) -> str:
    """`name` if it is a free unknown of `result` with a standard error; else a
    one-line `ParameterError` naming it."""
    free = result.free
    if isinstance(name, str) and name in free:
        if result.parameters[name].stderr is None or not np.isfinite(result.parameters[name].stderr):
            raise ParameterError(f"profile of {name!r}: the data do not determine it (no standard error), so it "
                                 "has no profile; fix it or add data")
        return name
    listed = ", ".join(free)
    if isinstance(name, str) and name in result.parameters:
        raise ParameterError(f"profile of {name!r}: it is fixed (at {result.parameters[name].value:g}), not a free "
                             f"unknown of the fit; free unknowns: {listed}")
    if isinstance(name, str):
        several = [n for n in free if n.split("[")[0] == name]
        if several:
            raise ParameterError(f"profile of {name!r}: it names {len(several)} unknowns ({', '.join(several)}); "
                                 "give one")
    raise ParameterError(f"profile of {name!r}: not a free unknown of the fit; free unknowns: {listed}")


def _check_grid(points, span):
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 3:
        raise ValueError(f"profile: points must be an integer of at least 3, not {points!r}")
    try:
        span = float(span)
    except (TypeError, ValueError):
        raise ValueError(f"profile: span must be a positive number (standard errors), not {span!r}") from None
    if not (math.isfinite(span) and span > 0):
        raise ValueError(f"profile: span must be a positive number (standard errors), not {span!r}")
    return int(points), span


def _check_level(level):
    if not (isinstance(level, (int, float, np.floating)) and 0 < float(level) < 1):
        raise ValueError(f"level must lie between 0 and 1 (e.g. 0.95), not {level!r}")


def _direction(result, index) -> np.ndarray:
    """d theta_hat(v) / dv of the linearised problem, ``H^-1[:, i] / H^-1[i, i]``
    (H = J^T J of the fit's weighted Jacobian J): the other unknowns' least-squares
    answer to a unit change of unknown i, ``-J_rest^+ J_i``, from the column-scaled
    J (its columns span ~1e-5 to 15 in the Gemini fit); 0 where J gives nothing
    finite."""
    jacobian = np.asarray(result.jacobian, dtype=float)
    direction = np.zeros(jacobian.shape[1] if jacobian.ndim == 2 else result.n_free)
    if jacobian.ndim == 2 and jacobian.shape[1] > 1 and np.all(np.isfinite(jacobian)):
        rest = np.delete(jacobian, index, axis=1)
        norms = np.linalg.norm(rest, axis=0)
        norms = np.where(norms > 0, norms, 1.0)
        with np.errstate(all="ignore"):
            solution = np.linalg.lstsq(rest / norms, -jacobian[:, index], rcond=None)[0] / norms
        direction = np.insert(np.where(np.isfinite(solution), solution, 0.0), index, 0.0)
    direction[index] = 1.0
    return direction


def _held_problem(problem, name):
    """`problem` with `name` moved from the free unknowns to the fixed ones (value set
    by `_at`), every other choice of the layout kept, the noise at the fit's sigmas
    (no longer re-estimated: the weights, ``problem.data.weight``, stay the fit's).

    The layout is rebuilt from the fit's own rather than by `Problem.build`, because
    ``fix={"C3": v}`` would also fix the flights' own ``C3[...]`` values where the fit
    gave some flights their own (`Layout.build` applies a base name to every flight);
    for every other fit the two agree (`tests/test_profile.py` checks it)."""
    layout = problem.layout
    free = tuple(n for n in layout.free if n != name)
    fixed = {name: 0.0, **layout.fixed}
    names_before = layout.names
    position = {n: i for i, n in enumerate(free + tuple(fixed))}
    renumber = np.array([position[n] for n in names_before], dtype=np.int32)
    held = Layout(layout.model, layout.flights, free, fixed, renumber[layout.coefficient_slots],
                  renumber[layout.initial_slots], layout.base, layout.flight)
    return dataclasses.replace(problem, layout=held, noise=problem.noise.fixed(problem.noise.sigma))


def _at(problem, name, value):
    """The held problem with `name` fixed at `value` (its first fixed slot)."""
    layout = problem.layout
    fixed = dict(layout.fixed)
    fixed[name] = float(value)
    return dataclasses.replace(problem, layout=dataclasses.replace(layout, fixed=fixed))


def _crossing(v, tau, estimate, target) -> float:
    """Where the monotone cubic through ``(v, tau)`` first crosses `target` going out
    from `estimate` (below it for a negative target); ``∓inf`` where it never does."""
    from scipy.interpolate import PchipInterpolator
    from scipy.optimize import brentq

    side = np.sign(target)
    order = np.argsort(side * (v - estimate))
    out = [k for k in order if side * (v[k] - estimate) >= 0]  # the estimate first, then outwards
    for a, b in zip(out, out[1:]):
        if side * tau[b] >= abs(target):
            if side * tau[a] >= abs(target):
                return float(v[a])
            curve = PchipInterpolator(v, tau)
            lo, hi = sorted((v[a], v[b]))
            return float(brentq(lambda u: float(curve(u)) - target, lo, hi, xtol=1e-12 * (hi - lo)))
    return -math.inf if side < 0 else math.inf


def _readonly(array, dtype=float) -> np.ndarray:
    array = np.array(array, dtype=dtype)
    array.flags.writeable = False
    return array


def _end(value) -> str:
    if math.isinf(value):
        return "-inf" if value < 0 else "+inf"
    return number(value, 6)
