"""`Problem`: a model, its flights and the layout of the unknowns, ready to solve.

A problem owns the one compiled residual function of a fit::

    r(theta) = measured - observed(theta)      (degrees, every flight, channel, station)

with zeros where nothing was measured, and its Jacobian by forward-mode
differentiation through the integrator (the paper's parametric differentiation).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Iterable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._data import Flights, as_flights
from ._errors import DataError, ParameterError, UnitsWarning
from ._model import Model
from ._parameters import Layout, split_name
from ._simulate import FlightArrays, Integrator, observe_flights, over_flights, solve_flight, stack_flights
from ._start import default_start


class Known(eqx.Module):
    """An evaluation already made at theta = `Arrays.start` (u = 0), which
    `jacobian_in_solve` returns instead of integrating again when `use` is true."""

    use: jax.Array  # () bool
    residuals: jax.Array  # (n,)
    jacobian: jax.Array  # (n, p) with respect to theta


class Arrays(eqx.Module):
    """Everything the compiled residual function reads, as arrays."""

    start: jax.Array  # (p,) theta where u = 0; `run_solver` also takes (K, p) candidates
    scale: jax.Array  # (p,) theta = start + scale * u
    fixed: jax.Array  # (q,) values of the fixed parameters
    coefficient_slots: jax.Array  # (F, n_coef) int
    initial_slots: jax.Array  # (F, n_states) int
    data: FlightArrays
    known: Known | None = None  # set by the compiled solve (`_fit._Ranked`)


def _observed(model, integrator, theta, arrays: Arrays):
    full = jnp.concatenate([theta, arrays.fixed])
    return observe_flights(
        model, integrator, full[arrays.coefficient_slots], full[arrays.initial_slots], arrays.data
    )


def residual_vector(model, integrator, theta, arrays: Arrays):
    """``measured - observed`` for every station and channel, flattened (zeros where
    not measured; ``inf`` for a flight whose integration failed)."""
    observed = _observed(model, integrator, theta, arrays)
    return jnp.where(arrays.data.mask > 0, arrays.data.measured - observed, 0.0).ravel()


@functools.partial(jax.jit, static_argnums=(0, 1))
def _jacobian_at(model, integrator, u, arrays: Arrays):
    """``(dr/du, r)`` by forward mode, flight by flight.

    Each flight is differentiated only with respect to its own coefficients and
    initial conditions (a few tangents, not one per unknown of the whole fit); the
    blocks are then placed in the columns of the unknowns they came from. Jitted, so
    that the solver loop's repeated traces reuse one trace of the integration.
    """
    theta = arrays.start + arrays.scale * u
    full = jnp.concatenate([theta, arrays.fixed])
    slots = jnp.concatenate([arrays.coefficient_slots, arrays.initial_slots], axis=1)  # (F, K)
    n_coef = arrays.coefficient_slots.shape[1]
    data = arrays.data

    def one(local, x, constants, knots, splines):
        def observed(v):
            out = solve_flight(model, integrator, v[:n_coef], v[n_coef:], x, constants, knots, splines)[1]
            return out, out

        return jax.jacfwd(observed, has_aux=True)(local)  # (S, C, K), (S, C)

    local_jacobian, observed = over_flights(one, full[slots], data.x, data.constants, data.knots, data.splines)
    measured = data.mask > 0
    residuals = jnp.where(measured, data.measured - observed, 0.0).ravel()
    # Column p of the fit's Jacobian collects every local derivative whose slot is p
    # (slots >= p index fixed values and fall outside).
    placement = (slots[:, :, None] == jnp.arange(theta.shape[0])).astype(theta.dtype)  # (F, K, P)
    local_jacobian = jnp.where(measured[..., None], -local_jacobian, 0.0)
    jacobian = jnp.einsum("fsck,fkp->fscp", local_jacobian, placement).reshape(residuals.shape[0], -1)
    return jacobian * arrays.scale, residuals


def jacobian_in_solve(model, integrator, u, arrays: Arrays):
    """`_jacobian_at`, traced under the empty abstract mesh that optimistix evaluates
    its closure-converted objective under: every call inside one compiled solve (the
    objective's primal, which optimistix traces for its shapes, and its JVP) then
    reuses one trace of the forward-mode integration (a call outside that context
    is traced again, ~1 s).

    With ``arrays.known`` in use, its evaluation (which the caller guarantees to be
    at u = 0) is returned, scaled, without integrating."""
    with jax.sharding.use_abstract_mesh(jax.sharding.AbstractMesh((), ())):
        known = arrays.known
        if known is None:
            return _jacobian_at(model, integrator, u, arrays)
        arrays = dataclasses.replace(arrays, known=None)
        return jax.lax.cond(known.use, lambda: (known.jacobian * arrays.scale, known.residuals),
                            lambda: _jacobian_at(model, integrator, u, arrays))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def scaled_residuals(model, integrator, u, arrays: Arrays):
    """``(r, dr/du)``: residuals as a function of the scaled unknowns ``u`` (theta =
    start + scale u), and their Jacobian (not differentiated: an output for the
    solver's `aux`).

    Its JVP materialises the forward-mode Jacobian once and multiplies: solvers that
    apply the linearisation several times per step (Levenberg-Marquardt) then replay
    a matrix product, not the integration. Its primal is the JVP's own evaluation,
    so a linearisation costs one trace and one integration.
    """
    jacobian, residuals = jacobian_in_solve(model, integrator, u, arrays)
    return residuals, jacobian


@scaled_residuals.defjvp
def _scaled_residuals_jvp(model, integrator, primals, tangents):
    u, arrays = primals
    du, _ = tangents
    jacobian, residuals = jacobian_in_solve(model, integrator, u, arrays)
    return (residuals, jacobian), (jacobian @ du, jnp.zeros_like(jacobian))


@eqx.filter_jit
def _residuals_and_jacobian(model, integrator, theta, arrays):
    """``(r, dr/dtheta)`` at theta, forward mode (compiled once per problem shape)."""

    def both(t):
        r = residual_vector(model, integrator, t, arrays)
        return r, r

    jacobian, residuals = jax.jacfwd(both, has_aux=True)(theta)
    return residuals, jacobian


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
    ) -> "Problem":
        """Check `flights` against `model`, resolve the parameter choices.

        Raises `DataError` for data the model cannot use and `ParameterError` for
        unknown or unusable parameter names.
        """
        flights = as_flights(flights)
        data = stack_flights(model, flights)
        layout = Layout.build(model, flights.names, fix=fix, per_flight=per_flight, free=free)
        problem = cls(model, flights, layout, integrator or Integrator(), data)
        problem._check_counts()
        problem._check_units()
        return problem

    # -- checks -------------------------------------------------------------------------

    def _check_counts(self):
        counts = np.asarray(self.data.mask).sum(axis=(1, 2))
        for i, flight in enumerate(self.flights):
            own = self.layout.names_of_flight(flight.name)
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
        for given, value in dict(guess or {}).items():
            for name in layout.resolve(given):
                if name in layout.fixed:
                    raise ParameterError(f"guess {given!r}: {name} is fixed (at {layout.fixed[name]:g})")
                # A bracketed guess beats a base-name guess for the same parameter.
                if split_name(given)[1] is not None or name not in chosen:
                    chosen[name] = _number(value, given)
        shared_fixed = {layout.base[n]: v for n, v in layout.fixed.items() if layout.flight[n] is None}
        defaults = default_start(self.model, self.flights, shared_fixed)
        candidates = [{}]
        if self.model.start is not None and not set(layout.free) <= set(chosen):
            try:
                suggested = self.model.start(self.model, self.flights, shared_fixed) or {}
            except Exception as error:  # a start heuristic must never stop a fit
                warnings.warn(f"model {self.model.name!r}: starting-value estimate failed ({error}); using defaults",
                              stacklevel=3)
                suggested = {}
            candidates = [suggested] if isinstance(suggested, Mapping) else list(suggested) or [{}]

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

    def _ssr(self, theta) -> float:
        """Sum of squared residuals at `theta` (inf where an integration fails)."""
        observed = self.observed(theta)
        mask = np.asarray(self.data.mask) > 0
        r = np.where(mask, np.asarray(self.data.measured) - observed, 0.0)
        ssr = float(np.sum(r**2))
        return ssr if np.isfinite(ssr) else np.inf

    # -- evaluation -------------------------------------------------------------------------

    def arrays(self, start, scale) -> Arrays:
        return Arrays(
            jnp.asarray(start, dtype=float),
            jnp.asarray(scale, dtype=float),
            jnp.asarray(self.layout.fixed_values, dtype=float),
            jnp.asarray(self.layout.coefficient_slots),
            jnp.asarray(self.layout.initial_slots),
            self.data,
        )

    def residuals_and_jacobian(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Residuals ``(N,)`` and their Jacobian ``(N, p)`` at `theta` (NumPy)."""
        theta = np.asarray(theta, dtype=float)
        r, j = _residuals_and_jacobian(
            self.model, self.integrator, jnp.asarray(theta), self.arrays(theta, np.ones_like(theta))
        )
        return np.asarray(r), np.asarray(j)

    def observed(self, theta) -> np.ndarray:
        """Observed channels ``(F, S, C)`` at `theta` (``inf`` where integration failed)."""
        theta = np.asarray(theta, dtype=float)
        return np.asarray(
            _observed_jit(self.model, self.integrator, jnp.asarray(theta), self.arrays(theta, np.ones_like(theta)))
        )

    def failed_flights(self, theta) -> list[str]:
        """Names of the flights whose integration fails at `theta`."""
        observed = self.observed(theta)
        return [f.name for f, o in zip(self.flights, observed) if not np.all(np.isfinite(o))]


_observed_jit = eqx.filter_jit(_observed)


def _number(value, name) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"guess {name!r}: {value!r} is not a number") from None
    if not np.isfinite(value):
        raise ParameterError(f"guess {name!r}: {value!r} is not finite")
    return value
