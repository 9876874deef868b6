"""`Problem`: a model, its flights and the layout of the unknowns, ready to solve.

A problem is one *member* of the differential corrections (`freeflight._corrections`):
its residual function::

    r(theta) = (measured - observed(theta)) / sigma      (every flight, station, channel)

with zeros where nothing was measured, sigma the noise model's (`freeflight._noise`;
1 for the paper's unweighted sum of squares), and its Jacobian by forward-mode
differentiation through the integrator (the paper's parametric differentiation;
`freeflight._evaluate`).

What `Problem.build` refuses, in one place for `fit`, `fit_batch` and `diagnose`:

- data the model cannot use (`DataError`, naming the flight and column): a missing
  channel or input, too few measured values, and any value the model reads (the
  stations ``x``, the measured channels, the known constants and profiles) of
  magnitude `LARGEST` (1e15) or more (`magnitude_problem`). At that size the
  products a fit forms stay far inside float64's range (~1.8e308): squared
  residuals in sums of squares, cubes in the cubic models' moments, the starting
  values' integrals of cubes over x (``|alpha|^3 x^2`` <= 1e75) and their squares
  in the Jacobian's normal products (<= 1e150); beyond it they overflow, and the
  host's LAPACK (the starting-value least squares, the covariance SVD) prints to
  stderr and fails. 1e15 is also where float64 stops resolving a unit (2^53 ~ 9e15),
  and no measurement in any unit comes near it (a range of 1e5 ft in micrometres is
  3e10). `fit_batch` gives such a flight the status ``"refused"`` instead, so
  that the other flights still fit.
- a problem with nothing to fit (`ParameterError`): every unknown fixed
  (`check_free`).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Iterable, Mapping

import jax.numpy as jnp
import numpy as np

from . import _evaluate
from . import _policy as policy
from ._blocks import Blocks
from ._data import Flights, for_model
from ._errors import DataError, ParameterError, UnitsWarning
from ._evaluate import Evaluation, Member
from ._interpolate import resolve as resolve_interpolation
from ._model import Model
from ._noise import Noise
from ._noise import resolve as resolve_noise
from ._parameters import Layout, mapping_argument, parameter_value, split_name
from ._simulate import FlightArrays, Integrator, pad_stations, stack_flights
from ._start import default_start, integrating

#: Values a fit reads (stations, measured channels, known constants and profiles)
#: must be below this in magnitude (see the module docstring).
LARGEST = 1e15


def magnitude_problem(model: Model, flight) -> str | None:
    """Why `flight` holds a value too large for `model` to fit (the first one, in
    the order x, measured channels, known constants, profiles), as a one-line
    message naming the flight, row (the station's 1-based position in the flight, in
    x order: "row 4 of the flight", not a line of the file), x, column and the
    limit; None when every value is below `LARGEST`.
    Columns the model does not read are not looked at."""
    columns = [("x", flight.x)] + [(name, flight.columns[name]) for name in
                                   (*model.channel_names, *model.constants, *model.profiles)
                                   if name in flight.columns]
    for name, values in columns:
        with np.errstate(invalid="ignore"):
            large = np.abs(np.asarray(values, dtype=float)) >= LARGEST  # NaN (not given) is never large
        if large.any():
            i = int(np.argmax(large))
            return (f"flight {flight.name!r}, row {i + 1} of the flight (x = {float(flight.x[i])!r}), column {name!r}: "
                    f"{float(values[i])!r} is beyond the magnitude limit of {LARGEST:g} on the values a fit reads; "
                    "rescale the data (other units)")
    return None


def check_free(layout: Layout) -> None:
    """Raise `ParameterError` when `layout` leaves nothing to fit (every unknown
    fixed); `Problem.build` and `fit_batch` call it."""
    if not layout.free:
        bases = ", ".join(dict.fromkeys(layout.base[n] for n in layout.fixed))
        raise ParameterError(f"every unknown is fixed ({bases}); nothing to fit: free one, or use simulate to "
                             "evaluate")


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """A least-squares problem: `model` fitted to `flights` with `layout` unknowns.

    Build one with `Problem.build`; `fit` does this for you.
    """

    model: Model
    flights: Flights
    layout: Layout
    integrator: Integrator
    data: FlightArrays
    noise: Noise = Noise("common", {})
    interpolation: Mapping[str, str] = dataclasses.field(default_factory=dict)

    @classmethod
    def build(
        cls,
        model: Model,
        flights,
        *,
        fix: Mapping[str, float] | None = None,
        per_flight: Iterable[str] = (),
        free: Iterable[str] = (),
        integrator: Integrator | None = None,
        noise=None,
        interpolation: Mapping[str, str] | None = None,
    ) -> "Problem":
        """Check `flights` against `model`, resolve the parameter choices, the noise
        model (`freeflight._noise.resolve`) and the interpolation of the known
        profiles (`freeflight._interpolate.resolve`).

        Raises `DataError` for data the model cannot use (a value of magnitude
        `LARGEST` or more among them: `magnitude_problem`; a ``sigma_`` column that
        does not fit the model) and `ParameterError` for unknown or unusable
        parameter names, sigmas or interpolations, or when every unknown is fixed.
        """
        flights = for_model(model, flights)
        interpolation = resolve_interpolation(model, interpolation)
        integrator = integrator or Integrator()
        data = stack_flights(model, flights, interpolation, integrator)
        for flight in flights:
            problem = magnitude_problem(model, flight)
            if problem:
                raise DataError(problem)
        layout = Layout.build(model, flights.names, fix=fix, per_flight=per_flight, free=free)
        check_free(layout)
        problem = cls(model, flights, layout, integrator, data, Noise("common", {}), interpolation)
        problem._check_counts()
        problem._check_units()
        return problem.with_noise(resolve_noise(noise, model, flights, len(layout.free)))

    def with_integrator(self, integrator: Integrator) -> "Problem":
        """This problem integrated by `integrator` (other tolerances alone: no new
        compilation)."""
        tolerance = np.tile(integrator.tolerance, (len(self.flights), 1))
        return dataclasses.replace(self, integrator=integrator, data=dataclasses.replace(self.data, tolerance=tolerance))

    def with_noise(self, noise: Noise) -> "Problem":
        """This problem weighted by `noise` (the same shapes: no new compilation)."""
        weight = noise.weights(self.model, self.flights, np.shape(self.data.measured))
        return dataclasses.replace(self, noise=noise, data=dataclasses.replace(self.data, weight=weight))

    # -- checks -------------------------------------------------------------------------

    def _check_counts(self):
        counts = np.asarray(self.data.mask).sum(axis=(1, 2))
        owned = self.layout.free_by_flight()
        for i, flight in enumerate(self.flights):
            own = owned.get(flight.name, ())
            if counts[i] < len(own):
                raise DataError(
                    f"flight {flight.name!r}: {int(counts[i])} measured values for {len(own)} unknowns of its "
                    f"own ({', '.join(own)})"
                )
            for c, channel in enumerate(self.model.channel_names):
                if not np.asarray(self.data.mask)[i, :, c].any():
                    raise DataError(f"flight {flight.name!r}: channel {channel!r} is not measured at any station")
        if self.n_observations <= len(self.layout.free):
            raise DataError(
                f"{self.n_observations} measured values for {len(self.layout.free)} unknowns: "
                "need more stations than unknowns"
            )

    def _check_units(self):
        for channel in self.model.channel_names:
            state = self.model.channels.get(channel) if isinstance(self.model.channels, Mapping) else None
            if self.model.units.get(f"{state}0") != "deg":
                continue
            largest = max(float(np.nanmax(np.abs(f.columns[channel]))) for f in self.flights)
            if 0 < largest < 1.0:
                warnings.warn(
                    f"channel {channel!r}: every value is below 1 (largest {largest:.3g}); radians? "
                    f"model {self.model.name!r} expects degrees",
                    UnitsWarning,
                    stacklevel=4,
                )

    # -- sizes ----------------------------------------------------------------------------

    @property
    def n_observations(self) -> int:
        """How many measured values enter the fit."""
        return int(np.asarray(self.data.mask).sum())

    @property
    def free(self) -> tuple[str, ...]:
        return self.layout.free

    # -- starting values --------------------------------------------------------------------

    def starting_values(self, guess: Mapping[str, float] | None = None) -> np.ndarray:
        """Starting values of the free unknowns: the user's guess, else the model's
        data-based start, else defaults (observed states from the first stations,
        held value or 0 for coefficients). A model's ``start`` may return several
        candidates; the one that simulates closest to the data wins."""
        starts = self.start_candidates(guess)
        return starts[0] if len(starts) == 1 else min(starts, key=self._ssr)

    def start_candidates(self, guess: Mapping[str, float] | None = None) -> np.ndarray:
        """The candidate starts ``(K, p)`` that `starting_values` chooses among (one
        row per candidate of the model's ``start``, the guess filled in on each);
        `solve` takes them as they are and chooses inside its compiled program."""
        layout = self.layout
        chosen: dict[str, float] = {}
        for given, value in mapping_argument(guess, "guess").items():
            for name in layout.resolve(given):
                if name in layout.fixed:
                    raise ParameterError(f"guess {given!r}: {name} is fixed (at {layout.fixed[name]:g})")
                # A bracketed guess beats a base-name guess for the same parameter.
                if split_name(given)[1] is not None or name not in chosen:
                    chosen[name] = parameter_value(value, f"guess {given!r}")
        defaults = self._defaults
        candidates = self._suggested if self.model.start is not None and not set(layout.free) <= set(chosen) else [{}]

        def assemble(suggested):
            values = []
            for name in layout.free:
                base = layout.base[name]
                options = [chosen.get(name), suggested.get(name), suggested.get(base), defaults.get(name),
                           self.model.held.get(base)]
                values.append(next((float(v) for v in options if v is not None and np.isfinite(v)), 0.0))
            return np.array(values, dtype=float)

        starts = np.array([assemble(c) for c in candidates])
        first = np.unique(starts, axis=0, return_index=True)[1]
        return starts[np.sort(first)]

    @functools.cached_property
    def _defaults(self) -> dict:
        """`default_start` of this problem (observed states at x = 0)."""
        return default_start(self.model, self.flights, self._shared_fixed)

    @functools.cached_property
    def _suggested(self) -> list[dict]:
        """The model's data-based start candidates, computed once per problem (a fit
        with a guess uses them twice: under the guess and alone)."""
        try:  # a heuristic's values are checked where they are used: its overflows need no warning
            with np.errstate(all="ignore"), integrating(self.integrator):
                suggested = self.model.start(self.model, self.flights, self._shared_fixed) or {}
        except Exception as error:  # a start heuristic must never stop a fit
            warnings.warn(f"model {self.model.name!r}: starting-value estimate failed ({error}); using defaults",
                          stacklevel=4)
            suggested = {}
        return [suggested] if isinstance(suggested, Mapping) else list(suggested) or [{}]

    @property
    def _shared_fixed(self) -> dict:
        layout = self.layout
        return {layout.base[n]: v for n, v in layout.fixed.items() if layout.flight[n] is None}

    def _ssr(self, theta) -> float:
        """Sum of squared residuals at `theta` (inf where an integration fails)."""
        observed = self.observed(theta)
        mask = np.asarray(self.data.mask) > 0
        r = np.where(mask, (np.asarray(self.data.measured) - observed) * np.asarray(self.data.weight), 0.0)
        ssr = float(np.sum(r**2))
        return ssr if np.isfinite(ssr) else np.inf

    # -- evaluation -------------------------------------------------------------------------

    @functools.cached_property
    def blocks(self) -> Blocks | None:
        """The block-arrow structure of this fit's Jacobian (`freeflight._blocks`), or
        None where the dense solve serves (few flights, nothing of a flight's own)."""
        shape = np.shape(self.data.mask)
        return Blocks.of(self.layout.coefficient_slots, self.layout.initial_slots, len(self.layout.free),
                         shape[1] * shape[2])

    @property
    def evaluation(self) -> Evaluation:
        """How the corrections evaluate this problem (model and integration)."""
        return Evaluation(self.model, self.integrator.program)

    def padded(self) -> "Problem":
        """This problem with its stations padded to `policy.station_bucket` (the
        added ones unmeasured), the form a single fit's compiled solve takes, so
        that files of similar length share one program (`freeflight._compiled`);
        `freeflight._corrections.trimmed` cuts its outcomes back."""
        stations = np.shape(self.data.mask)[1]
        bucket = policy.station_bucket(stations)
        return self if bucket == stations else dataclasses.replace(self, data=pad_stations(self.data, bucket))

    def member(self, candidates) -> Member:
        """This problem as a member of the corrections, from `candidates` ``(K, p)``
        (or one start ``(p,)``) of the free unknowns (NumPy), padded to a multiple
        of `policy.CANDIDATES` rows so that one compiled program serves most
        problems."""
        candidates = np.atleast_2d(np.asarray(candidates, dtype=float))
        k = len(candidates)
        width = -(-k // policy.CANDIDATES) * policy.CANDIDATES
        padded = np.concatenate([candidates, np.repeat(candidates[-1:], width - k, axis=0)])
        return Member(padded, np.asarray(k), np.asarray(self.layout.fixed_values, dtype=float),
                      np.asarray(self.layout.coefficient_slots), np.asarray(self.layout.initial_slots),
                      self.data)

    def residuals_and_jacobian(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Residuals ``(N,)`` and their Jacobian ``(N, p)`` at `theta` (NumPy)."""
        theta = np.asarray(theta, dtype=float)
        r, j = _evaluate.residuals_and_jacobian(self.evaluation, jnp.asarray(theta), self.member(theta))
        return np.asarray(r), np.asarray(j)

    def observed(self, theta) -> np.ndarray:
        """Observed channels ``(F, S, C)`` at `theta` (``inf`` where integration failed)."""
        theta = np.asarray(theta, dtype=float)
        return np.asarray(_evaluate.observed(self.evaluation, jnp.asarray(theta), self.member(theta)))

    def failed_flights(self, theta) -> list[str]:
        """The flights whose evaluation fails at `theta`, for a message: a flight
        whose integration fails by its name alone (``run575``: where it failed is not
        kept), one that integrates but whose residuals or Jacobian are not finite
        there (an overflow) by its name and the first row where they are not
        (``run575 (row 4 of the flight, x = 21.96, alpha)``; row: the station's
        1-based position in the flight), one whose sum of squares alone overflows
        by its name and that.
        Empty when every flight evaluates."""
        observed = self.observed(theta)
        failed = {}
        for flight, o in zip(self.flights, observed):
            if not np.all(np.isfinite(o)):
                failed[flight.name] = flight.name
        if len(failed) < len(self.flights):
            with np.errstate(all="ignore"):
                r, j = self.residuals_and_jacobian(theta)
                shape = np.shape(self.data.mask)
                r, j = r.reshape(shape), j.reshape(shape + (-1,))
                for f, flight in enumerate(self.flights):
                    if flight.name in failed:
                        continue
                    bad = ~np.isfinite(r[f]) | ~np.all(np.isfinite(j[f]), axis=-1)
                    if bad.any():
                        s, c = np.unravel_index(int(np.argmax(bad)), bad.shape)
                        failed[flight.name] = (f"{flight.name} (row {s + 1} of the flight, x = {float(flight.x[s])!r}, "
                                               f"{self.model.channel_names[c]})")
                    elif not np.isfinite(np.sum(r[f] ** 2)):
                        failed[flight.name] = f"{flight.name} (its sum of squares overflows)"
        return [failed[f.name] for f in self.flights if f.name in failed]
