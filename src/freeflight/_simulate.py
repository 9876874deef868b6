"""Integrate a model with diffrax and observe its channels at the stations.

Everything here is pure JAX and differentiable in forward mode
(``adjoint=diffrax.ForwardMode()``), so `jax.jacfwd` of the observed channels with
respect to coefficients and initial conditions is the paper's parametric
differentiation (Eq. 5 and 6), done by the autodiff system instead of by hand.

A failed integration (blow-up, step budget spent) never produces numbers: its
observed values are ``inf``, which the fitter treats as a rejected step and the
public `simulate` reports as a `SimulationError`.

diffrax is imported by the functions that integrate, not by this module: a process
that loads its compiled programs stored (a warm ``freeflight fit``) never imports it
(issue #21).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import DataError, ParameterError, SimulationError
from ._interpolate import evaluate_spline, padded_spline
from ._interpolate import resolve as resolve_interpolation
from ._model import Model, check_vector_field_output
from ._cache import quiet_jit

if TYPE_CHECKING:
    import diffrax


@dataclasses.dataclass(frozen=True)
class Integrator:
    """How the equations of motion are integrated.

    **Arguments:**

    - `solver`: a diffrax solver, adaptive explicit Runge-Kutta; None (the default)
      for `UnrolledTsit5`, diffrax's Tsit5 with its stages written out (the same
      results at a third to half of the cost; ``diffrax.Tsit5()`` works too).
      `stepper` is the solver in use; an `UnrolledTsit5()` given is kept as None,
      so that it is the same integrator (and compiled program) as the default.
    - `rtol`, `atol`: step-size controller tolerances. The defaults keep the
      integration error near 1e-4 deg (measured on the four Gemini flights: at most
      7e-5 deg against a 1e-12 integration), a thousandth of range measurement
      noise (~0.1 deg); fitted values then lie within 5e-5 standard errors of the
      1e-12 fit's, at 2.4x fewer steps than 1e-8. Tighten them for noise-free
      studies of the integration itself.
    - `max_steps`: step budget of one flight's integration; exceeding it fails the
      integration (reported, never hidden).
    - `blow_up`: the integration stops as failed once any state exceeds
      ``blow_up * (1 + max |initial state|)`` (states the model declares
      ``unbounded`` excepted). A trial point of a fit whose motion
      diverges (or turns stiff on the way) then costs tens of steps, not the whole
      budget; raise it for models whose states legitimately grow a hundredfold.
    """

    solver: diffrax.AbstractSolver | None = None
    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = 4096
    blow_up: float = 100.0

    def __post_init__(self):
        if self.solver is not None:  # diffrax is imported already, and with it `_tsit5`
            from ._tsit5 import UnrolledTsit5

            if type(self.solver) is UnrolledTsit5:  # the default, named: equal to it (one program)
                object.__setattr__(self, "solver", None)

    @property
    def stepper(self) -> diffrax.AbstractSolver:
        """The diffrax solver that integrates: `solver`, or `UnrolledTsit5`."""
        if self.solver is not None:
            return self.solver
        from ._tsit5 import UnrolledTsit5

        return UnrolledTsit5()

    @property
    def tolerance(self) -> np.ndarray:
        """``(rtol, atol)``: data of a compiled program (`FlightArrays.tolerance`),
        so that tightening them compiles nothing new."""
        return np.array([self.rtol, self.atol], dtype=float)

    @property
    def program(self) -> "Integrator":
        """This integrator as compiled programs hold it: without its tolerances,
        which arrive as data."""
        return dataclasses.replace(self, rtol=0.0, atol=0.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class FlightArrays:
    """Flights stacked for one compiled call; every array has leading axis = flight.

    Stations are padded to a common count by repeating each flight's last station,
    with ``mask`` zero there, so flights of different lengths share one shape.
    """

    x: jax.Array  # (F, S) stations
    measured: jax.Array  # (F, S, C) measured channels, 0 where not measured
    mask: jax.Array  # (F, S, C) 1.0 where measured
    constants: jax.Array  # (F, K) known per-flight constants
    knots: jax.Array  # (F, P, M) profile spline knots
    splines: jax.Array  # (F, P, M - 1, 4) profile spline coefficients
    weight: jax.Array  # (F, S, C) 1 / sigma of every measured value (`freeflight._noise`), 1.0 unweighted
    breaks: jax.Array  # (F, B) knots of the profiles interpolated linearly or held: the integration steps to each
    tolerance: jax.Array  # (F, 2) the integration's rtol and atol (`Integrator.tolerance`)


def stack_flights(model: Model, flights: Sequence, interpolation: Mapping[str, str] | None = None,
                  integrator: Integrator | None = None) -> FlightArrays:
    """Check that `flights` carry what `model` needs and stack them into arrays,
    each profile interpolated as `interpolation` says (``{profile: kind}``,
    `freeflight._interpolate.KINDS`; default cubic), every weight 1, the
    tolerances `integrator`'s (default `Integrator()`).

    The arrays are NumPy (host side); compiled functions take them as they are.
    Raises `DataError` naming the flight and column for a missing channel or input,
    a constant that varies, or a profile that does not cover the stations or (for
    ``density``) is not positive.
    """
    n_stations = max(f.n_stations for f in flights)
    channels = model.channel_names
    measured = np.zeros((len(flights), n_stations, len(channels)))
    mask = np.zeros_like(measured)
    x = np.zeros((len(flights), n_stations))
    constants = np.zeros((len(flights), len(model.constants)))
    profile_data = [[_profile(model, f, name) for name in model.profiles] for f in flights]
    n_knots = max([len(k) for per_flight in profile_data for k, _ in per_flight] or [2])
    knots = np.zeros((len(flights), len(model.profiles), n_knots))
    splines = np.zeros((len(flights), len(model.profiles), n_knots - 1, 4))
    for i, flight in enumerate(flights):
        n = flight.n_stations
        if flight.x[0] < 0:
            raise DataError(
                f"flight {flight.name!r}: station at x = {flight.x[0]:g} < 0; initial conditions "
                "refer to x = 0, so shift x to start at or after 0"
            )
        if flight.x[-1] <= 0:
            raise DataError(f"flight {flight.name!r}: all stations at x = 0; nothing to integrate")
        x[i, :n], x[i, n:] = flight.x, flight.x[-1]
        if model.check_data is not None:
            model.check_data(model, flight)
        for c, name in enumerate(channels):
            values = _column(model, flight, name, "measured channel")
            given = np.isfinite(values)
            measured[i, :n, c] = np.where(given, values, 0.0)
            mask[i, :n, c] = given
        for k, name in enumerate(model.constants):
            _column(model, flight, name, "known constant")
            constants[i, k] = flight.constant(name)
        for p, (profile_x, profile_values) in enumerate(profile_data[i]):
            kind = (interpolation or {}).get(model.profiles[p], "cubic")
            knots[i, p], splines[i, p] = padded_spline(profile_x, profile_values, n_knots, kind)
    return FlightArrays(x, measured, mask, constants, knots, splines, np.ones_like(measured),
                        _breaks(model, profile_data, interpolation),
                        np.tile((integrator or Integrator()).tolerance, (len(flights), 1)))


def pad_stations(data: FlightArrays, n: int) -> FlightArrays:
    """`data` with `n` stations per flight (at least its own): the added ones
    repeat each flight's last station, unmeasured (mask 0, weight 1), as
    `stack_flights` pads a shorter flight."""
    extra = n - np.shape(data.x)[1]
    if extra <= 0:
        return data

    def more(a, value):
        a = np.asarray(a)
        return np.concatenate([a, np.full((a.shape[0], extra) + a.shape[2:], value, dtype=a.dtype)], axis=1)

    x = np.asarray(data.x)
    return dataclasses.replace(data, x=np.concatenate([x, np.repeat(x[:, -1:], extra, axis=1)], axis=1),
                               measured=more(data.measured, 0.0), mask=more(data.mask, 0.0),
                               weight=more(data.weight, 1.0))


def _breaks(model, profile_data, interpolation) -> np.ndarray:
    """``(F, B)``: every flight's knots of the profiles that are not smooth (linear,
    held: `freeflight._interpolate`), sorted, padded by repeating the last; B = 0
    when every profile is cubic."""
    kinds = interpolation or {}
    rough = [p for p, name in enumerate(model.profiles) if kinds.get(name, "cubic") != "cubic"]
    per_flight = [np.unique(np.concatenate([flight[p][0] for p in rough])) if rough else np.zeros(0)
                  for flight in profile_data]
    width = max([len(b) for b in per_flight] or [0])
    return np.array([np.concatenate([b, np.repeat(b[-1:], width - len(b))]) for b in per_flight]).reshape(
        len(profile_data), width)


def _column(model, flight, name, what):
    if name not in flight.columns:
        raise DataError(
            f"flight {flight.name!r}: model {model.name!r} needs the {what} {name!r}, "
            f"which the data lacks (columns: {', '.join(flight.columns) or 'none'})"
        )
    return flight.columns[name]


def _profile(model, flight, name):
    _column(model, flight, name, "known profile")
    profile_x, values = flight.profile(name)
    if profile_x[0] > flight.x[0] or profile_x[-1] < flight.x[-1]:
        raise DataError(
            f"flight {flight.name!r}: profile {name!r} covers x = {profile_x[0]:g}..{profile_x[-1]:g} "
            f"but the stations span {flight.x[0]:g}..{flight.x[-1]:g}"
        )
    if name == "density" and np.any(values <= 0):
        raise DataError(f"flight {flight.name!r}: profile 'density' must be positive (min {values.min():g})")
    return profile_x, values


def flight_functions(model: Model, coefficients, constants, knots, splines):
    """``(rhs(s, y), observe(s, y))`` of one flight: the model's vector field and
    observation on state vectors (ordered as ``model.states``), with the flight's
    coefficients (ordered as ``model.coefficients``), constants and profiles."""
    coef = dict(zip(model.coefficients, coefficients))

    def inputs_at(s):
        inputs = {name: constants[k] for k, name in enumerate(model.constants)}
        for p, name in enumerate(model.profiles):
            inputs[name] = evaluate_spline(knots[p], splines[p], s)
        return inputs

    def rhs(s, y):
        derivatives = model.vector_field(s, dict(zip(model.states, y)), coef, inputs_at(s))
        check_vector_field_output(model, derivatives)
        return jnp.stack([jnp.asarray(derivatives[name], dtype=y.dtype) for name in model.states])

    def observe(s, y):
        observed = model.observation(s, dict(zip(model.states, y)), coef, inputs_at(s))
        return jnp.stack([jnp.asarray(observed[c], dtype=y.dtype) for c in model.channel_names])

    return rhs, observe


def blow_up_limit(model: Model, integrator: Integrator, initial):
    """``(bounded, limit)``: which states count (not in ``model.unbounded``), and the
    magnitude past which an integration from `initial` (``(..., n_states)``: one
    limit per row) has blown up: `Integrator.blow_up` times 1 + the largest bounded
    initial state."""
    bounded = np.array([s not in model.unbounded for s in model.states])
    return bounded, integrator.blow_up * (1.0 + jnp.max(jnp.where(bounded, jnp.abs(initial), 0.0), axis=-1))


def controller(tolerance, breaks=None, norm=None):
    """The step-size controller: PID at `tolerance` ``(rtol, atol)`` (traced), stepping
    to every point of `breaks` (``(B,)``: the knots of profiles that are not smooth,
    where the vector field has a corner or a jump) when there are any."""
    import diffrax

    options = {} if norm is None else {"norm": norm}
    pid = diffrax.PIDController(rtol=tolerance[0], atol=tolerance[1], **options)
    if breaks is None or breaks.shape[-1] == 0:
        return pid
    return diffrax.ClipStepSizeController(pid, jump_ts=breaks)


def solve_flight(model: Model, integrator: Integrator, coefficients, initial, x, constants, knots, splines,
                 breaks=None, tolerance=None):
    """One flight integrated from x = 0 and observed at stations `x`.

    `coefficients` and `initial` are vectors ordered as ``model.coefficients`` and
    ``model.initial_conditions`` (`Model.initial_state` makes the state at x = 0); `breaks` the knots of profiles that are not smooth
    (`controller`); `tolerance` ``(rtol, atol)`` (default the integrator's). Returns ``(states (S, n_states), observed (S, C), result)``;
    both arrays are ``inf`` everywhere if the integration failed, and ``result`` is
    diffrax's status code.
    """
    import diffrax

    field, observe = flight_functions(model, coefficients, constants, knots, splines)
    initial = model.initial_state(initial, coefficients, constants)

    def rhs(s, y, args):
        return field(s, y)

    bounded, limit = blow_up_limit(model, integrator, initial)
    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        integrator.stepper,
        t0=0.0,
        t1=x[-1],
        dt0=None,
        y0=initial,
        saveat=diffrax.SaveAt(ts=x),
        stepsize_controller=controller(integrator.tolerance if tolerance is None else tolerance, breaks),
        adjoint=diffrax.ForwardMode(),
        max_steps=integrator.max_steps,
        event=diffrax.Event(lambda t, y, args, **kwargs: jnp.max(jnp.where(bounded, jnp.abs(y), 0.0)) > limit),
        throw=False,
    )
    observed = jax.vmap(observe)(x, solution.ys)
    ok = (solution.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(observed))
    return jnp.where(ok, solution.ys, jnp.inf), jnp.where(ok, observed, jnp.inf), solution.result


def over_flights(function, *arrays):
    """``jax.vmap(function)(*arrays)`` over the leading (flight) axis, except that a
    single flight is passed to `function` directly: a vmapped integration (a while
    loop with a batched predicate) costs 2.5x even for one member (measured: the
    forward-mode Jacobian of one B1 flight 0.63 -> 0.25 ms)."""
    if jax.tree.leaves(arrays)[0].shape[0] == 1:
        return jax.tree.map(lambda a: a[None], function(*jax.tree.map(lambda a: a[0], arrays)))
    return jax.vmap(function)(*arrays)


_solve_flight = quiet_jit(solve_flight)


def simulate(
    model: Model | str,
    values: Mapping[str, float],
    x,
    *,
    constants: Mapping[str, float] | None = None,
    profiles: Mapping[str, tuple] | None = None,
    integrator: Integrator = Integrator(),
    interpolation: Mapping[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """Integrate `model` from x = 0 and return every state and channel at `x`.

    **Arguments:**

    - `model`: a `Model` or a catalog name.
    - `values`: every coefficient and initial condition by base name (``"C3"``,
      ``"alpha0"``); held coefficients default to their held value.
    - `x`: stations, non-decreasing, ``x >= 0``.
    - `constants`: known per-flight constants, e.g. ``{"Ix_Iy": 0.6}``.
    - `profiles`: known profiles as ``{name: (x_knots, values)}``, covering `x`.
    - `integrator`: solver and tolerances.
    - `interpolation`: ``{profile: "cubic" | "linear" | "previous"}`` (default
      cubic; `freeflight._interpolate`).

    **Returns:** ``{name: array}`` for every state and every channel. Raises
    `SimulationError` if the integration fails.
    """
    from .models import get

    model = get(model)
    x = np.asarray(x, dtype=float)
    constants, profiles = dict(constants or {}), dict(profiles or {})
    values = {**model.held, **values}
    missing = [n for n in model.parameters if n not in values]
    unknown = sorted(set(values) - set(model.parameters))
    if missing or unknown:
        raise ParameterError(
            f"simulate {model.name!r}: " + "; ".join(
                part for part in (missing and f"missing values for {', '.join(missing)}",
                                  unknown and f"unknown parameters {', '.join(unknown)}") if part)
        )
    lacking = [n for n in model.constants if n not in constants] + [n for n in model.profiles if n not in profiles]
    if lacking:
        raise DataError(f"simulate {model.name!r}: missing known inputs {', '.join(lacking)}")
    kinds = resolve_interpolation(model, interpolation)
    width = max([len(profiles[n][0]) for n in model.profiles] or [2])
    parts = [padded_spline(np.asarray(profiles[n][0]), np.asarray(profiles[n][1]), width, kinds[n])
             for n in model.profiles]
    knots = np.array([k for k, _ in parts]).reshape(len(parts), width)
    splines = np.array([s for _, s in parts]).reshape(len(parts), width - 1, 4)
    rough = [n for n in model.profiles if kinds[n] != "cubic"]
    breaks = np.unique(np.concatenate([np.asarray(profiles[n][0], dtype=float) for n in rough])) if rough else None
    states, observed, result = _solve_flight(
        model,
        integrator,
        jnp.array([values[c] for c in model.coefficients], dtype=float),
        jnp.array([values[name] for name in model.initial_conditions], dtype=float),
        jnp.asarray(x),
        jnp.array([constants[c] for c in model.constants], dtype=float),
        jnp.asarray(knots),
        jnp.asarray(splines),
        None if breaks is None else jnp.asarray(breaks),
    )
    states, observed = np.asarray(states), np.asarray(observed)
    if not np.all(np.isfinite(states)):
        row = int(np.argmax(~np.all(np.isfinite(states), axis=1)))
        where = f"before x = {float(np.asarray(x)[row]):g}"
        import diffrax

        if result == diffrax.RESULTS.event_occurred:
            why = (f"a state exceeded the blow-up guard {where} (Integrator.blow_up = {integrator.blow_up:g} x "
                   "(1 + the largest initial state)): the motion diverges from these values, e.g. it starts "
                   "beyond the angle where the restoring moment changes sign")
        else:
            why = f"{diffrax.RESULTS[result]} {where}"
        raise SimulationError(f"simulate {model.name!r}: integration failed: {why}")
    out = {s: states[:, i] for i, s in enumerate(model.states)}
    out.update({c: observed[:, i] for i, c in enumerate(model.channel_names)})
    return out
