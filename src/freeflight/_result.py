"""`FitResult`: the frozen record of a fit, with `summary()`, JSON and DataFrames.

Conventions, stated once:

- residual = measured - fitted, in the channels' units (degrees), in `residuals`
  and `sd_per_channel`; the fit minimises the sum of squares (SSR) of the residuals
  divided by their sigmas (`freeflight._noise`: 1 for the default ``"common"``
  noise, so there the SSR is in the channels' units);
- ``sd`` = sqrt(SSR / (n - p)), n measured values, p free unknowns: with common
  noise the estimate of the measurement noise and the paper's "standard deviation
  of the fit"; with per-channel or known sigmas the normalised one (~1 when the
  sigmas describe the residuals; its square is the reduced chi-square);
- ``noise``: ``{channel: sigma}`` in the channels' units (estimated or given);
- ``sd_per_flight``: root mean square of that flight's weighted residuals;
  ``sd_per_channel``: of that channel's residuals, in its unit (no
  degrees-of-freedom correction);
- ``sd_history``: sd at the start and after each accepted correction;
- standard errors: the square roots of the diagonal of the covariance
  ``sd^2 (J^T J)^-1`` (J the Jacobian of the weighted residuals at the solution;
  ``(J^T J)^-1`` for known sigmas), widened for autocorrelated residuals
  (`freeflight._statistics`; ``stderr_white`` keeps the white-noise value); a parameter
  in a combination the data cannot determine (rank-deficient J) has ``stderr=None``
  (`freeflight._statistics` computes them, for batches too).
"""

from __future__ import annotations

import dataclasses
import types
import warnings
from collections.abc import Mapping

import numpy as np

from . import _blocks
from . import _statistics
from ._corrections import outcome_status, solution_finite
from ._errors import IdentifiabilityWarning, ParameterError
from ._io import provenance
from ._noise import channel_units
from ._text import cell, in_length, number

# Pairs correlated above this, with a relative error above `POOR_RELATIVE_ERROR`,
# are reported as poorly determined.
POOR_CORRELATION = 0.95
POOR_RELATIVE_ERROR = 0.5


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """One line of the paper-style log: iteration, sd (deg), largest relative correction."""

    iteration: int
    sd: float
    max_relative_correction: float


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One resolved parameter of a fit.

    ``stderr`` is None for a fixed parameter and for one the data cannot determine
    (``determined=False``); it allows for autocorrelated residuals where the fit
    found them (`freeflight._statistics`), and ``stderr_white`` is the value that
    assumes independent residuals. ``stderr_dof``: the degrees of freedom of the
    variance ``stderr^2`` (n - p for white residuals; Satterthwaite's for colored
    ones, where the residual model is estimated from few effective samples), for
    Student-t intervals (`FitResult.interval`). ``unit`` is the model's unit of it
    (``Model.units``, in the length unit L of the data), empty where the model gives
    none.
    """

    name: str
    value: float
    stderr: float | None
    fixed: bool
    base: str
    flight: str | None
    determined: bool = True
    unit: str = ""
    stderr_white: float | None = None
    stderr_dof: float | None = None

    @property
    def relative_error(self) -> float | None:
        """``stderr / |value|`` (None when either is missing or the value is 0)."""
        if self.stderr is None or self.value == 0:
            return None
        return self.stderr / abs(self.value)


def _readonly(array) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.flags.writeable = False
    return array


@dataclasses.dataclass(frozen=True, eq=False)
class FitResult:
    """The outcome of `fit`: values, uncertainties, fit statistics and status.

    Main attributes: `parameters` (``{name: Parameter}``), `converged`, `status`
    (``"converged"``, ``"max-iterations"``, ``"diverged"``, ``"non-finite"``,
    ``"stalled"``, ``"integration-failed"``, ``"failed"``), `message`, `iterations`
    (accepted corrections), `steps` (solver steps, rejected ones included), `sd`,
    `sd_per_flight`, `sd_per_channel`, `sd_history`, `covariance` and `correlation`
    (over `free`), `jacobian` (of the residual vector with respect to `free` at the
    solution), `fitted` and `residuals` (``{flight: {channel: array at the
    stations}}``, NaN where not measured), `warnings`, `start` (where the corrections
    started: ``"data"``, the model's data-based starting values, or ``"guess"``, the
    user's guess with data-based values for what it does not name), `start_values`
    (``{free name: value}`` the corrections started from), `residual_model`
    (``{channel: (AR order, lag-1 correlation)}`` of the residuals along the
    stations) and `residual_correlation` (``{channel: autocorrelation at lags 0..L}``
    of that model; ``[1.0]`` for white residuals), which the diagnosis whitens by;
    `timings` (``{phase: seconds}`` of the `fit` call: reading the data, the
    starting values, loading stored programs or tracing and compiling new ones,
    solving, the rest; `freeflight._compiled`).
    """

    problem: object
    parameters: Mapping[str, Parameter]
    converged: bool
    status: str
    message: str
    solver: str
    iterations: int
    sd: float
    sd_per_flight: Mapping[str, float]
    sd_per_channel: Mapping[str, float]
    sd_history: tuple[float, ...]
    log: tuple[IterationRecord, ...]
    covariance: np.ndarray
    fitted: Mapping[str, Mapping[str, np.ndarray]]
    residuals: Mapping[str, Mapping[str, np.ndarray]]
    ssr: float
    n_observations: int
    warnings: tuple[str, ...]
    stored_jacobian: np.ndarray  # (m, p), or (F, S C, K) in flight blocks (a joint fit by blocks): see `jacobian`
    steps: int = 0
    start: str = "data"
    start_values: Mapping[str, float] = dataclasses.field(default_factory=dict)
    noise: Mapping[str, float] = dataclasses.field(default_factory=dict)
    noise_model: str = "common"
    residual_model: Mapping[str, tuple[int, float]] = dataclasses.field(default_factory=dict)
    residual_correlation: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
    relaxations: int = 0
    notes: tuple[str, ...] = ()  # what the fitting did and said (a start set aside, a tightened integration), among `warnings`
    refits: tuple[tuple[int, str], ...] = ()  # (entry of `log`, why) where a refit from the solution began:
    # "noise" (the per-channel sigmas re-estimated) or "integration" (tighter tolerances)
    timings: Mapping[str, float] = dataclasses.field(default_factory=dict)  # seconds by phase of the call
    # that made it (`freeflight._compiled.PHASES`: read, start, load, trace, compile, store, solve, other)

    # -- derived -----------------------------------------------------------------------

    @property
    def model(self):
        return self.problem.model

    @property
    def flights(self):
        return self.problem.flights

    @property
    def free(self) -> tuple[str, ...]:
        return self.problem.layout.free

    @property
    def values(self) -> dict[str, float]:
        """``{name: value}`` of every parameter, free and fixed."""
        return {n: p.value for n, p in self.parameters.items()}

    @property
    def free_values(self) -> np.ndarray:
        return np.array([self.parameters[n].value for n in self.free])

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the free parameters (NaN rows for undetermined ones)."""
        sigma = np.sqrt(np.diag(self.covariance))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = self.covariance / np.outer(sigma, sigma)
        for i, name in enumerate(self.free):
            if not self.parameters[name].determined:
                corr[i, :] = corr[:, i] = np.nan
        return corr

    @property
    def n_free(self) -> int:
        return len(self.free)

    @property
    def bic(self) -> float:
        """Bayesian information criterion, Gaussian errors of unknown variance
        (``-inf`` for a zero sum of squares)."""
        return float(_statistics.information_criteria(self.ssr, self.n_observations, self.n_free)[1])

    @property
    def aic(self) -> float:
        """Akaike information criterion (``-inf`` for a zero sum of squares)."""
        return float(_statistics.information_criteria(self.ssr, self.n_observations, self.n_free)[0])

    @property
    def residual_vector(self) -> np.ndarray:
        """The residuals the fit minimises as one vector (divided by their sigmas;
        flights x stations x channels, stations padded to the longest flight; 0 where
        not measured): the rows of `jacobian`."""
        shape = np.asarray(self.problem.data.mask).shape
        vector = np.zeros(shape)
        for i, flight in enumerate(self.flights):
            for k, channel in enumerate(self.model.channel_names):
                values = np.asarray(self.residuals[flight.name][channel])
                vector[i, : len(values), k] = np.nan_to_num(values)
        return (vector * np.asarray(self.problem.data.weight)).ravel()

    def values_of(self, flight: str) -> dict[str, float]:
        """``{base name: value}`` of every coefficient and initial condition as `flight`
        uses them (its own value where it has one, else the shared one)."""
        layout = self.problem.layout
        return {base: self.parameters[layout.name_used(base, flight)].value for base in self.model.parameters}

    def predict(self, flight: str, x=None, *, points: int = 400) -> dict[str, np.ndarray]:
        """The fitted motion of `flight` at `x` (default: a fine grid from 0 to its last
        station): ``{"x": x, state or channel: values}``, for plotting."""
        from ._simulate import simulate

        record = self.flights[flight]
        x = np.linspace(0.0, record.x[-1], points) if x is None else np.asarray(x, dtype=float)
        out = simulate(
            self.model, self.values_of(flight), x,
            constants={c: record.constant(c) for c in self.model.constants},
            profiles={p: record.profile(p) for p in self.model.profiles},
            integrator=self.problem.integrator, interpolation=self.problem.interpolation,
        )
        return {"x": x, **out}

    def profile(self, name: str, *, points: int = 21, span: float = 4.0):
        """The likelihood profile of the free unknown `name` (`freeflight._profile`):
        `name` held at `points` values over ``value +- span * stderr`` (extended
        where needed), every other unknown refitted, all in one batched call."""
        from ._profile import profile

        return profile(self, name, points=points, span=span)

    def intervals(self, names=None, *, level: float = 0.95, points: int = 21):
        """Profile intervals of `names` (default: the shared free coefficients) as one
        `freeflight._profile.Intervals` (a table, its JSON and a figure)."""
        from ._profile import intervals

        return intervals(self, names, level=level, points=points)

    def interval(self, name: str, level: float = 0.95, *, method: str = "profile") -> tuple[float, float]:
        """The `level` confidence interval of the free unknown `name`: ``"profile"``
        (likelihood profile, Bates & Watts' profile t; an end the profile never
        reaches is infinite) or ``"linear"`` (``value +- t stderr``, Student's t
        with the parameter's `Parameter.stderr_dof` degrees of freedom: n - p for
        white residuals, fewer where the residuals' correlation was estimated)."""
        from ._profile import check_name, t_quantile, interval

        if method == "profile":
            return interval(self, name, level)
        if method != "linear":
            raise ParameterError(f"interval method {method!r}: use 'profile' or 'linear'")
        name = check_name(self, name)
        parameter = self.parameters[name]
        half = t_quantile(level, parameter.stderr_dof or max(self.n_observations - self.n_free, 1)) * parameter.stderr
        return parameter.value - half, parameter.value + half

    def coefficients(self, reference, **options):
        """The fitted constants as tabulated aerodynamic coefficients (Cm_alpha,
        Cmq + Cm_alpha-dot, trim angle, Magnus, cubic terms) with linearly propagated
        standard errors, given `reference` quantities; `options` (e.g.
        ``convention="qd/V"``) as `freeflight.coefficients`."""
        from ._coefficients import coefficients

        return coefficients(self, reference, **options)

    # -- presentation -------------------------------------------------------------------

    def summary(self, correlation_threshold: float = 0.9, *, length_unit: str | None = None) -> str:
        """A Markdown report like lmfit's: statistics, values ± standard errors
        (relative %) with units, correlations above the threshold, warnings.
        `length_unit` (``"ft"``, ``"m"``): the unit of x, written for the units'
        length symbol L (default: L stays)."""
        lines = [
            f"## Fit of `{self.model.name}` to {len(self.flights)} flight(s)",
            "",
            f"- status: **{self.status}**{'' if self.converged else ' (NOT converged)'} after "
            f"{self.iterations} iteration(s), solver {self.solver}, from the "
            f"{'guess' if self.start == 'guess' else 'data-based start'}; {self.message}",
            f"- measured values: {self.n_observations}, free unknowns: {self.n_free}",
            f"- noise: {self._noise_text(length_unit)}",
            f"- {'standard deviation' if self.noise_model == 'common' else 'normalised standard deviation'}: "
            f"{number(self.sd, 6)} (history: {', '.join(number(s) for s in self.sd_history)})",
            f"- per flight: {', '.join(f'{k} {number(v)}' for k, v in self.sd_per_flight.items())}"
            + ("" if self.noise_model == "common" else " (normalised)"),
            f"- per channel: {', '.join(self._channel_text(c, length_unit) for c in self.sd_per_channel)}",
            (f"- chi-square {number(self.ssr, 6)}, reduced chi-square {number(self.reduced_chi_square, 4)}, "
             if self.noise_model == "known" else f"- SSR {number(self.ssr, 6)}, ")
            + f"AIC {number(self.aic, 6)}, BIC {number(self.bic, 6)}"
            + (" (undefined: the fit is exact, zero sum of squares)" if self.ssr == 0 else ""),
            "",
            "| parameter | value | std. error | relative | " + ("unit |" if length_unit else "unit (L: unit of x) |") + " |",
            "|---|---|---|---|---|---|",
        ]
        for p in self.parameters.values():
            unit = cell(in_length(p.unit, length_unit))
            if p.fixed:
                lines.append(f"| {cell(p.name)} | {number(p.value, 6)} | | | {unit} | fixed |")
            elif not p.determined:
                lines.append(f"| {cell(p.name)} | {number(p.value, 6)} | undetermined | | {unit} | "
                             "not determined by the data |")
            else:
                rel = p.relative_error
                lines.append(f"| {cell(p.name)} | {number(p.value, 6)} | {number(p.stderr, 3)} | "
                             f"{'' if rel is None else number(100 * rel, 3) + '%'} | {unit} | |")
        pairs = self.correlated_pairs(correlation_threshold)
        if pairs:
            lines += ["", f"Correlations above {correlation_threshold}:", ""]
            lines += [f"- {a} / {b}: {c:+.4f}" for a, b, c in pairs]
        if self.warnings:
            lines += ["", "Warnings:", ""] + [f"- {w}" for w in self.warnings]
        return "\n".join(lines)

    def _noise_text(self, length_unit) -> str:
        units = channel_units(self.model)

        def level(c):
            return f"{c} {number(self.noise[c])}" + (f" {in_length(units[c], length_unit)}" if units[c] else "")

        levels = ", ".join(level(c) for c in self.noise)
        if self.noise_model == "common":
            return "common, estimated (one sigma for every channel: the standard deviation)"
        if self.noise_model == "per-channel":
            return (f"per channel, estimated by maximum likelihood ({self.relaxations} relaxation(s)): {levels}")
        return f"known sigmas: {levels}" + (" (root mean square of the per-station sigmas)"
                                            if self.problem.noise.columns else "")

    def _channel_text(self, channel, length_unit) -> str:
        unit = channel_units(self.model)[channel]
        text = f"{channel} {number(self.sd_per_channel[channel])}" + (f" {in_length(unit, length_unit)}" if unit else "")
        if self.noise_model != "common" and self.noise.get(channel):
            text += f" ({number(self.sd_per_channel[channel] / self.noise[channel], 3)} sigma)"
        return text

    @property
    def jacobian(self) -> np.ndarray:
        """The Jacobian ``(m, p)`` of the residual vector with respect to `free` at the
        solution (a joint fit by blocks keeps it in flight blocks and places it here
        on request: ``m x p`` values)."""
        if self.stored_jacobian.ndim == 3:
            return _readonly(_blocks.dense(self.problem.blocks, self.stored_jacobian))
        return self.stored_jacobian

    @property
    def chi_square(self) -> float | None:
        """``sum ((measured - fitted) / sigma)^2`` for known sigmas; None where the fit
        estimated the noise."""
        return self.ssr if self.noise_model == "known" else None

    @property
    def reduced_chi_square(self) -> float:
        """The minimised sum of squares over the degrees of freedom ``n - p`` (``sd^2``):
        near 1 when known sigmas describe the residuals."""
        return self.sd**2

    def __str__(self) -> str:
        return self.summary()

    def _repr_markdown_(self) -> str:  # Jupyter shows the summary, not the record
        return self.summary()

    def __repr__(self) -> str:
        return (f"FitResult({self.model.name!r}, {len(self.flights)} flight(s), {self.status}, "
                f"sd {number(self.sd, 4)}, {self.n_free} free unknowns)")

    def correlated_pairs(self, threshold: float = 0.9) -> list[tuple[str, str, float]]:
        corr = self.correlation
        pairs = []
        for i in range(self.n_free):
            for j in range(i + 1, self.n_free):
                if np.isfinite(corr[i, j]) and abs(corr[i, j]) > threshold:
                    pairs.append((self.free[i], self.free[j], float(corr[i, j])))
        return sorted(pairs, key=lambda item: -abs(item[2]))

    def to_dict(self) -> dict:
        """The documented JSON structure (see docs/json.md), as Python objects."""
        corr = self.correlation
        return {
            "model": self.model.name,
            "converged": self.converged,
            "status": self.status,
            "message": self.message,
            "solver": self.solver,
            "start": self.start,
            "iterations": self.iterations,
            "sd": self.sd,
            "sd_per_flight": dict(self.sd_per_flight),
            "sd_per_channel": dict(self.sd_per_channel),
            "history": list(self.sd_history),
            "n_observations": self.n_observations,
            "n_free": self.n_free,
            "noise_model": self.noise_model,
            "noise": dict(self.noise),
            "relaxations": self.relaxations,
            "residual_model": {c: {"ar_order": o, "lag1": r} for c, (o, r) in self.residual_model.items()},
            "ssr": self.ssr,
            "chi_square": self.chi_square,
            "reduced_chi_square": self.reduced_chi_square,
            "aic": float(self.aic),
            "bic": float(self.bic),
            "parameters": {
                n: {"value": p.value, "stderr": p.stderr, "stderr_white": p.stderr_white, "stderr_dof": p.stderr_dof,
                    "fixed": p.fixed,
                    "determined": p.determined, "unit": p.unit}
                for n, p in self.parameters.items()
            },
            "start_values": dict(self.start_values),
            "correlation": {
                a: {b: (float(corr[i, j]) if np.isfinite(corr[i, j]) else None) for j, b in enumerate(self.free)}
                for i, a in enumerate(self.free)
            },
            "warnings": list(self.warnings),
            "provenance": provenance(self.flights),
        }

    def to_json(self, path=None, *, indent: int = 2, overwrite: bool = False) -> str:
        """The result as strict JSON text (`freeflight._io.dumps`: non-finite numbers are
        null and listed under ``"non_finite"``); also written atomically to `path` when
        given. An existing file is replaced only with ``overwrite=True``; the file the
        flights were read from, never (`DataError`)."""
        from ._io import to_json

        return to_json(self.to_dict(), path, indent=indent, overwrite=overwrite,
                       inputs=[self.flights.source])

    def to_dataframe(self):
        """A pandas DataFrame: one row per parameter (value, stderr, relative, fixed,
        base, flight, determined, unit)."""
        import pandas as pd

        rows = [
            {"name": p.name, "value": p.value, "stderr": p.stderr, "relative_error": p.relative_error,
             "fixed": p.fixed, "base": p.base, "flight": p.flight, "determined": p.determined, "unit": p.unit}
            for p in self.parameters.values()
        ]
        return pd.DataFrame(rows).set_index("name")

    def residuals_dataframe(self):
        """A long pandas DataFrame of residuals: flight, x, channel, measured, fitted, residual."""
        import pandas as pd

        rows = []
        for flight in self.flights:
            for channel, fitted in self.fitted[flight.name].items():
                measured = flight.columns[channel]
                for x, m, f in zip(flight.x, measured, fitted):
                    rows.append({"flight": flight.name, "x": x, "channel": channel, "measured": m,
                                 "fitted": f, "residual": m - f})
        return pd.DataFrame(rows)


def make_result(problem, outcome, *, solver: str, notes=()) -> FitResult:
    """Assemble a `FitResult` from one member's `Outcome` row (NumPy) of the
    corrections, falling back to its best recorded iterate if the solution does not
    integrate (`outcome_status`)."""
    status = outcome_status(outcome)
    theta, residuals, jacobian = (np.asarray(a, dtype=float) for a in (outcome.theta, outcome.residuals,
                                                                        outcome.jacobian))
    records = iteration_records(problem, outcome)
    if not solution_finite(outcome):
        theta = best_iterate(outcome)
        residuals, jacobian = problem.residuals_and_jacobian(theta)
    if not np.all(np.isfinite(residuals)):  # not even the best iterate integrates
        raise AssertionError("the starting point integrated; the best iterate must too")
    converged = status == "converged"
    layout = problem.layout
    stats = _statistics.statistics(residuals, jacobian, problem.n_observations, scaled=problem.noise.estimated,
                                   layout=np.shape(problem.data.mask), blocks=problem.blocks)
    sd = float(stats.sd)
    covariance = stats.covariance
    undetermined = {n for n, ok in zip(layout.free, stats.determined) if not ok}
    messages = _undetermined_messages(stats, layout.free)
    parameters = {}
    free_index = {n: i for i, n in enumerate(layout.free)}
    for name in layout.names:
        if name in free_index:
            i = free_index[name]
            determined = name not in undetermined
            parameters[name] = Parameter(name, float(theta[i]), float(stats.stderr[i]) if determined else None,
                                         False, layout.base[name], layout.flight[name], determined,
                                         problem.model.units.get(layout.base[name], ""),
                                         float(stats.stderr_white[i]) if determined else None,
                                         float(stats.stderr_dof[i]) if determined else None)
        else:
            parameters[name] = Parameter(name, layout.fixed[name], None, True, layout.base[name], layout.flight[name],
                                         unit=problem.model.units.get(layout.base[name], ""))
    fitted, resid, per_flight, per_channel = _per_flight(problem, residuals)
    messages += _poorly_determined(parameters, covariance, layout.free, undetermined)
    residual_models = {c: (int(o), float(r)) for c, o, r in zip(problem.model.channel_names, stats.ar_order, stats.lag1)}
    colored = [f"{c} (AR({o}), lag-1 correlation {r:.2f})" for c, (o, r) in residual_models.items() if o > 0]
    if colored:
        ratios = np.asarray([p.stderr / p.stderr_white for p in parameters.values() if p.stderr and p.stderr_white]
                            or [np.nan])
        messages.append(f"the residuals are autocorrelated along the stations in {', '.join(colored)}: the standard "
                        f"errors allow for it ({number(np.nanmin(ratios), 3)} to {number(np.nanmax(ratios), 3)} "
                        "times the white-noise ones, stderr_white)")
    for message in messages:
        warnings.warn(message, IdentifiabilityWarning, stacklevel=4)
    sd_history = tuple(r.sd for r in records) or (sd,)
    message = "; ".join(list(notes) + [_MESSAGES[status]])
    return FitResult(
        problem=problem,
        parameters=types.MappingProxyType(parameters),
        converged=converged,
        status=status,
        message=message,
        solver=solver,
        iterations=max(len(records) - 1, 0),
        sd=sd,
        sd_per_flight=types.MappingProxyType(per_flight),
        sd_per_channel=types.MappingProxyType(per_channel),
        sd_history=sd_history,
        log=tuple(records),
        covariance=_readonly(covariance),
        fitted=types.MappingProxyType(fitted),
        residuals=types.MappingProxyType(resid),
        ssr=float(stats.ssr),
        n_observations=problem.n_observations,
        warnings=tuple(messages),
        stored_jacobian=_readonly(jacobian),
        steps=int(outcome.steps),
        noise=types.MappingProxyType(_noise_levels(problem, float(stats.sd))),
        noise_model=problem.noise.kind,
        residual_model=types.MappingProxyType(residual_models),
        residual_correlation=types.MappingProxyType(
            {c: _readonly(np.trim_zeros(stats.correlation[:, i], "b")) for i, c in enumerate(problem.model.channel_names)}),
        start_values=types.MappingProxyType(dict(zip(layout.free, map(float, np.asarray(outcome.start)))))
        if np.all(np.isfinite(np.asarray(outcome.start, dtype=float))) else types.MappingProxyType({}),
    )


_MESSAGES = {
    "converged": "converged: corrections and residual changes below tolerance",
    "max-iterations": "stopped at the iteration budget before converging; values are the best iterate",
    "diverged": "the corrections diverged; values are the best iterate",
    "non-finite": "non-finite values during the solve; values are the best iterate",
    "stalled": "no trial step was accepted for many steps in a row; values are the best iterate",
    "integration-failed": "the final point did not integrate; values are the best iterate",
    "start-failed": "the starting values do not integrate",
    "failed": "the solver failed; values are the best iterate",
}


def iteration_records(problem, outcome) -> list[IterationRecord]:
    """The paper-style log of one member's `Outcome`: sd at the start and after each
    accepted correction, and the largest relative change of an unknown (0 where the
    iterates' unknowns were not recorded)."""
    dof = max(problem.n_observations - len(problem.free), 1)
    count = int(outcome.count)
    losses = np.asarray(outcome.history_loss)[:count]
    ys = np.asarray(outcome.history_y)[:count]
    start, scale = np.asarray(outcome.start), np.asarray(outcome.scale)
    records, previous = [], None
    for index, loss in enumerate(losses):
        correction = 0.0
        if ys.shape[-1]:
            theta = start + scale * ys[index]
            if previous is not None and theta.size:
                correction = float(np.max(np.abs(theta - previous)
                                          / np.maximum(np.abs(theta), np.abs(previous)).clip(1e-300)))
            previous = theta
        records.append(IterationRecord(index, float(np.sqrt(2 * loss / dof)), correction))
    return records


def best_iterate(outcome) -> np.ndarray:
    """The recorded iterate of least sum of squares (the start if none is finite)."""
    count = int(outcome.count)
    losses = np.asarray(outcome.history_loss)[:count]
    ys = np.asarray(outcome.history_y)[:count]
    finite = np.isfinite(losses)
    if not finite.any() or not ys.shape[-1]:
        return np.asarray(outcome.start, dtype=float)
    i = int(np.argmin(np.where(finite, losses, np.inf)))
    return np.asarray(outcome.start) + np.asarray(outcome.scale) * ys[i]


def _undetermined_messages(stats, names) -> list[str]:
    """A warning naming each combination of unknowns the data cannot determine."""
    messages = []
    for vector in np.asarray(stats.null_space)[np.asarray(stats.null)]:
        involved = [(names[i], vector[i]) for i in np.argsort(-np.abs(vector)) if abs(vector[i]) > _statistics.INVOLVED]
        combination = " ".join(f"{c:+.2f}*{n}" for n, c in involved)
        messages.append(f"the data cannot determine the combination {combination} (scaled); "
                        "fix one of these or add flights that separate them")
    return messages


def _poorly_determined(parameters, covariance, names, undetermined):
    messages = []
    sigma = np.sqrt(np.clip(np.diag(covariance), 0, None))
    for i, name in enumerate(names):
        p = parameters[name]
        if name in undetermined or p.relative_error is None or p.relative_error < POOR_RELATIVE_ERROR:
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = covariance[i] / (sigma[i] * sigma)
        corr[i] = 0
        j = int(np.nanargmax(np.abs(corr))) if len(names) > 1 else i
        if j != i and abs(corr[j]) > POOR_CORRELATION:
            messages.append(
                f"{name} is poorly determined ({100 * p.relative_error:.0f}% standard error): "
                f"correlated {corr[j]:+.3f} with {names[j]}"
            )
    return messages


def _noise_levels(problem, sd: float) -> dict[str, float]:
    """``{channel: sigma}`` in the channels' units: the common noise's estimate
    (`sd`), the per-channel or known sigmas the fit weighed by; for sigmas given per
    station, their root mean square over the measured stations."""
    noise, model = problem.noise, problem.model
    if noise.kind == "common":
        return dict.fromkeys(model.channel_names, sd)
    mask = np.asarray(problem.data.mask) > 0
    weight = np.asarray(problem.data.weight)
    return {c: float(np.sqrt(np.mean(1.0 / weight[..., k][mask[..., k]] ** 2))) if c in noise.columns
            else float(noise.sigma[c]) for k, c in enumerate(model.channel_names)}


def residuals_in_units(problem, residuals) -> np.ndarray:
    """The weighted residual vector of `problem` as ``(F, S, C)`` residuals in the
    channels' units (0 where not measured)."""
    shape = np.asarray(problem.data.mask).shape
    return np.asarray(residuals).reshape(shape) / np.asarray(problem.data.weight)


def _per_flight(problem, residuals):
    model = problem.model
    weighted = np.asarray(residuals).reshape(np.asarray(problem.data.mask).shape)
    residuals = residuals_in_units(problem, residuals)
    mask = np.asarray(problem.data.mask) > 0
    measured = np.asarray(problem.data.measured)
    fitted, resid, per_flight = {}, {}, {}
    for i, flight in enumerate(problem.flights):
        n = flight.n_stations
        r = np.where(mask[i, :n], residuals[i, :n], np.nan)
        f = np.where(mask[i, :n], measured[i, :n] - residuals[i, :n], np.nan)
        resid[flight.name] = types.MappingProxyType({c: _readonly(r[:, k]) for k, c in enumerate(model.channel_names)})
        fitted[flight.name] = types.MappingProxyType({c: _readonly(f[:, k]) for k, c in enumerate(model.channel_names)})
        per_flight[flight.name] = float(np.sqrt(np.mean(weighted[i, :n][mask[i, :n]] ** 2)))
    per_channel = {
        c: float(np.sqrt(np.sum(residuals[..., k][mask[..., k]] ** 2) / mask[..., k].sum()))
        for k, c in enumerate(model.channel_names)
    }
    return fitted, resid, per_flight, per_channel
