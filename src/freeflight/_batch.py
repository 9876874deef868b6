"""`fit_batch`: thousands of independent fits, one compiled call per chunk of flights.

Every flight is its own least-squares problem (its own coefficients and initial
conditions), all with the same model and the same choice of unknowns. The flights
of a chunk are solved together by one batched Levenberg-Marquardt loop written for
the batch, not by vmapping the single-fit solver (benchmarks/README.md has the
measurements behind these choices):

- The Jacobian of every flight is materialised once per iteration by forward mode
  (one integration carrying the p tangents, the paper's parametric
  differentiation). Tangent j perturbs unknown j of every flight at once; flights
  do not interact, so this yields every flight's own Jacobian.
- Flights with the same stations share one step sequence: their states are stacked
  into one ODE state whose step-size control takes, at each step, the largest
  error of any flight (every flight is integrated at least as finely as it would be
  alone). If one flight's integration fails (a wild trial point), that evaluation
  is redone flight by flight, so the failure stays with that flight.
- The linearised problems are solved in batch through the SVD of each flight's
  scaled Jacobian; damping, acceptance and termination are decided per flight.
  Termination: the Gauss-Newton correction of a flight is below
  ``atol + rtol * |u|`` in scaled unknowns (a unit change of a scaled unknown moves
  that flight's residuals by about one degree), which is at least as strict as the
  single fit's criterion.

Conventions for flights that fail: ``converged`` is False, ``status`` says why
(``"max-iterations"``, ``"diverged"``, ``"start-failed"``), and their `values` and
`stderr` are NaN; the best iterate reached stays available in `best`. A failing
flight never changes the results of the others beyond the integration tolerance
(shared step sequences make results depend on the company a flight keeps at the
level of the integrator's rtol/atol).

Several devices (``jax.devices()``): each chunk is split along the flight axis into
one equal block per device, and every device solves its block alone (no
communication). In one process the blocks are dispatched asynchronously, one call
per device; across processes (``jax.distributed.initialize()``) they form one
``jax.shard_map`` program over the global ``Mesh(devices, ("flights",))`` with
``PartitionSpec("flights")``, each process passing its own flights and getting
their results; see docs/scaling.md.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import pathlib
import time
import types
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._data import as_flights
from ._errors import DataError, ParameterError, UnitsWarning
from ._interpolate import evaluate_spline
from ._model import Model, check_vector_field_output
from ._parameters import Layout, split_name
from ._problem import Problem
from ._result import RANK_TOLERANCE
from ._simulate import FlightArrays, Integrator, solve_flight, stack_flights
from ._start import _cumulative, _fair, pitch_cubic_start

#: Termination: a flight has converged when, for every unknown, the Gauss-Newton
#: correction still to come is below ``RTOL * |theta|`` or moves the residuals by
#: less than ``ATOL`` degrees (in scaled unknowns). This tests the correction
#: still to come, where the single fit tests the last step taken; measured, it
#: lands within ~1e-8 of the minimum for one or two more iterations.
RTOL = 1e-8
ATOL = 1e-8
#: Below that the integration's own noise (1e-8 relative) can hide the minimum: a
#: flight whose Gauss-Newton correction would gain less than `FLOOR` of its sum of
#: squares (under ~1e-4 standard errors) and whose step no longer lowers the sum of
#: squares by more than rounding has converged.
FLOOR = 1e-8
#: Flights per chunk and device when `chunk_size` is not given. On a CPU the
#: cost per fit is lowest near 128 (smaller chunks pay per-step overhead, larger
#: ones leave the cache and wait longer for their slowest flight; measured in
#: benchmarks/README.md); an accelerator wants thousands of flights in flight.
DEFAULT_CHUNK = {"cpu": 128}
DEFAULT_CHUNK_ACCELERATOR = 8192
#: Status names, indexed by the kernel's status codes.
STATUS = ("converged", "max-iterations", "diverged", "start-failed")
_CONVERGED, _MAX_ITERATIONS, _DIVERGED, _START_FAILED = range(4)
_MESSAGES = {
    "converged": "converged: Gauss-Newton correction below tolerance",
    "max-iterations": "stopped at the iteration budget; values are NaN, best iterate in `best`",
    "diverged": "no step reduced the sum of squares (or Gauss-Newton diverged); values are NaN",
    "start-failed": "the starting values do not integrate; give a better guess for this flight",
}


# ----------------------------------------------------------------------------------------
# Persistent compilation cache
# ----------------------------------------------------------------------------------------


def enable_compilation_cache(path: str | os.PathLike | None = None, *, cacheable_checks: bool = True) -> pathlib.Path:
    """Keep compiled programs on disk so that a second process skips compilation.

    **Arguments:**

    - `path`: the cache folder; default ``$FREEFLIGHT_CACHE`` or
      ``~/.cache/freeflight/jax``. Created if missing.
    - `cacheable_checks`: JAX never stores a program containing host callbacks,
      and equinox's runtime checks (inside diffrax) are host callbacks unless
      ``EQX_ON_ERROR=nan``; True sets that for programs traced from now on (a
      failed check then yields NaN, which freeflight treats as a failed
      integration). Programs with other callbacks (the iteration log of `fit`)
      still compile in every process.

    **Returns:** the folder used. Every compilation taking 0.1 s or more is stored,
    whatever its size (JAX's default keeps only those over 1 s). Only XLA's
    compilation is saved: tracing the program in Python is repeated by every
    process. Call it before the first fit of the process.
    """
    from jax.experimental.compilation_cache import compilation_cache

    folder = pathlib.Path(path or os.environ.get("FREEFLIGHT_CACHE") or "~/.cache/freeflight/jax").expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    compilation_cache.reset_cache()  # a compile before this call would have fixed "no cache"
    if cacheable_checks:
        from equinox import _errors

        if hasattr(_errors, "EQX_ON_ERROR"):  # read by equinox at trace time
            _errors.EQX_ON_ERROR = "nan"
    return folder


# ----------------------------------------------------------------------------------------
# The compiled kernel: batched residuals, Jacobians and Levenberg-Marquardt
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Kernel:
    """What the compiled batch solve is (static: a new kernel is a new compilation).

    - `shared_steps`: integrate the flights of a block with one step sequence
      (requires identical stations); else each flight has its own.
    - `jacobian`: ``"forward"`` (forward-mode sensitivities) or a relative step
      ``h`` for one-sided finite differences (``dtheta = h * |theta|``, or ``h``
      at 0), for the robustness benchmark.
    - `damped`: Levenberg-Marquardt; False is the paper's plain Gauss-Newton (every
      finite full step is taken).
    """

    model: Model
    integrator: Integrator
    shared_steps: bool = True
    jacobian: str | float = "forward"
    damped: bool = True
    rtol: float = RTOL
    atol: float = ATOL


class Members(eqx.Module):
    """A batch of independent problems with one layout; leading axis = member.

    `data` holds ``(B, F, ...)`` arrays: F flights per member (1 for `fit_batch`).
    """

    start: jax.Array  # (B, p) starting values of the free unknowns
    fixed: jax.Array  # (B, q) values of the fixed parameters
    data: FlightArrays


def _solve_shared(model, integrator, coefficients, initial, x, constants, knots, splines):
    """All flights (leading axis n) integrated as one ODE on common stations `x`.

    Step-size control uses the largest per-flight RMS error, so each flight is
    integrated at least as accurately as alone; a flight that blows up (non-finite
    or beyond `BLOWN_UP`) is frozen and fails alone. Returns ``(observed (n, S, C),
    ok)``: observed ``inf`` for a failed flight, `ok` False when the integration
    as a whole failed (step budget).
    """
    names = model.states

    def inputs_at(s, k, kn, sp):
        inputs = {name: k[i] for i, name in enumerate(model.constants)}
        for i, name in enumerate(model.profiles):
            inputs[name] = evaluate_spline(kn[i], sp[i], s)
        return inputs

    def one_rhs(s, y, c, k, kn, sp):
        derivatives = model.vector_field(s, dict(zip(names, y)), dict(zip(model.coefficients, c)),
                                         inputs_at(s, k, kn, sp))
        check_vector_field_output(model, derivatives)
        return jnp.stack([jnp.asarray(derivatives[name], dtype=y.dtype) for name in names])

    def rhs(s, ys, args):
        derivatives = jax.vmap(one_rhs, in_axes=(None, 0, 0, 0, 0, 0))(s, ys, coefficients, constants, knots, splines)
        # A flight that blows up is frozen where it is (and fails below) instead of
        # dragging every flight's steps to nothing.
        return jnp.where(_alive(ys) & jnp.all(jnp.isfinite(derivatives), axis=1, keepdims=True), derivatives, 0.0)

    def worst_flight(error):  # error: (n, n_states), already scaled by atol + rtol |y|
        error = jnp.where(jnp.isfinite(error), error, 0.0)
        return jnp.max(jnp.sqrt(jnp.mean(error**2, axis=1)))

    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        integrator.solver,
        t0=0.0,
        t1=x[-1],
        dt0=None,
        y0=initial,
        saveat=diffrax.SaveAt(ts=x),
        stepsize_controller=diffrax.PIDController(rtol=integrator.rtol, atol=integrator.atol, norm=worst_flight),
        adjoint=diffrax.ForwardMode(),
        max_steps=integrator.max_steps,
        throw=False,
    )
    ys = jnp.swapaxes(solution.ys, 0, 1)  # (n, S, n_states)

    def observe(s, y, c, k, kn, sp):
        observed = model.observation(s, dict(zip(names, y)), dict(zip(model.coefficients, c)),
                                     inputs_at(s, k, kn, sp))
        return jnp.stack([jnp.asarray(observed[ch], dtype=y.dtype) for ch in model.channel_names])

    per_station = jax.vmap(observe, in_axes=(0, 0, None, None, None, None))
    observed = jax.vmap(per_station, in_axes=(None, 0, 0, 0, 0, 0))(x, ys, coefficients, constants, knots, splines)
    ok = solution.result == diffrax.RESULTS.successful
    flight_ok = ok & jnp.all(_alive(jnp.reshape(ys, (ys.shape[0], -1))), axis=1) \
        & jnp.all(jnp.isfinite(observed), axis=(1, 2))
    return jnp.where(flight_ok[:, None, None], observed, jnp.inf), ok


#: A state beyond this magnitude marks a flight's integration as blown up.
BLOWN_UP = 1e10


def _alive(ys):
    """Per row of `ys` (flights x values): finite and not blown up, keepdims."""
    return jnp.all(jnp.isfinite(ys) & (jnp.abs(ys) < BLOWN_UP), axis=-1, keepdims=True)


def _residuals(kernel: Kernel, theta, fixed, slots, data: FlightArrays):
    """``(r (B, m), ok (B,), whole)``: measured - observed of every member (0 where
    not measured); `ok` per member; `whole` False when a shared-step integration
    failed as a whole (its step budget), so that it must be redone flight by flight."""
    model, integrator = kernel.model, kernel.integrator
    full = jnp.concatenate([theta, fixed], axis=1)
    coefficients, initial = full[:, slots[0]], full[:, slots[1]]  # (B, F, .)
    b, f = coefficients.shape[:2]

    def flat(a):
        return a.reshape((b * f,) + a.shape[2:])

    args = (flat(coefficients), flat(initial))
    inputs = (flat(data.constants), flat(data.knots), flat(data.splines))
    if kernel.shared_steps:
        observed, whole = _solve_shared(model, integrator, *args, data.x[0, 0], *inputs)
    else:
        def solve(c, y0, x, k, kn, sp):
            return solve_flight(model, integrator, c, y0, x, k, kn, sp)[1]

        observed, whole = jax.vmap(solve)(args[0], args[1], flat(data.x), *inputs), jnp.asarray(True)
    observed = observed.reshape(data.measured.shape)
    ok = jnp.all(jnp.isfinite(observed), axis=(1, 2, 3))
    r = jnp.where(data.mask > 0, data.measured - observed, 0.0).reshape(b, -1)
    return r, ok, whole


def _evaluate_with(kernel: Kernel, theta, fixed, slots, data):
    """``(r, J = dr/dtheta (B, m, p), ok, whole)`` of every member (see `_residuals`)."""
    p = theta.shape[1]
    if kernel.jacobian == "forward":
        def shifted(d):  # d (p,) moves unknown j of every member: flights are independent
            r, ok, whole = _residuals(kernel, theta + d, fixed, slots, data)
            return r, (r, ok, whole)

        jacobian, (r, ok, whole) = jax.jacfwd(shifted, has_aux=True)(jnp.zeros(p, dtype=theta.dtype))
        return r, jacobian, ok, whole
    step = float(kernel.jacobian) * jnp.where(theta != 0, jnp.abs(theta), 1.0)  # (B, p)
    r, ok, whole = _residuals(kernel, theta, fixed, slots, data)

    def column(j):
        moved = theta + jax.nn.one_hot(j, p, dtype=theta.dtype) * step
        rj, okj, wholej = _residuals(kernel, moved, fixed, slots, data)
        return (rj - r) / jnp.take(step, j, axis=1)[:, None], okj, wholej

    columns, oks, wholes = jax.lax.map(column, jnp.arange(p))
    return r, jnp.moveaxis(columns, 0, -1), ok & jnp.all(oks, axis=0), whole & jnp.all(wholes)


def _evaluate(kernel: Kernel, theta, fixed, slots, data, alone):
    """As `_evaluate_with`. With shared steps, a failed integration is redone flight
    by flight, and so is every evaluation when `alone` (a traced bool) is set: one
    program serves both, so the per-flight polish costs no compilation."""
    if not kernel.shared_steps:
        return _evaluate_with(kernel, theta, fixed, slots, data)[:3]
    b, m, p = theta.shape[0], data.mask[0].size, theta.shape[1]
    idle = lambda: (jnp.zeros((b, m)), jnp.zeros((b, m, p)), jnp.zeros(b, bool), jnp.asarray(False))  # noqa: E731
    shared = jax.lax.cond(alone, idle, lambda: _evaluate_with(kernel, theta, fixed, slots, data))
    per_flight = dataclasses.replace(kernel, shared_steps=False)
    return jax.lax.cond(alone | ~shared[3], lambda: _evaluate_with(per_flight, theta, fixed, slots, data)[:3],
                        lambda: shared[:3])


def _column_scale(jacobian):
    norms = jnp.linalg.norm(jacobian, axis=1)  # (B, p)
    usable = jnp.isfinite(norms) & (norms > 0)
    return jnp.where(usable, 1.0 / jnp.where(usable, norms, 1.0), 1.0)


def _steps(jacobian, r, lam):
    """Damped (``lam``) and Gauss-Newton corrections from the SVD of ``J`` (B, m, p)."""
    u, s, vt = jnp.linalg.svd(jacobian, full_matrices=False)
    projected = jnp.einsum("bmk,bm->bk", u, r)
    usable = s > RANK_TOLERANCE * s[:, :1]
    inverse = jnp.where(usable, 1.0 / jnp.where(usable, s, 1.0), 0.0)
    gauss_newton = -jnp.einsum("bkp,bk->bp", vt, inverse * projected)
    damped = -jnp.einsum("bkp,bk->bp", vt, s / (s**2 + lam[:, None]) * projected)
    return damped, gauss_newton, s[:, 0]


def solve_members(kernel: Kernel, max_iterations, members: Members, slots, alone=False, enough=0.0, release=0.0):
    """Batched differential corrections of every member from ``members.start``.

    Pure JAX (jit/shard_map it). The loop's first pass evaluates the start (one
    evaluation site in the program keeps compilation short); every later pass is
    one Levenberg-Marquardt (or Gauss-Newton) step for each active member.
    With ``max_iterations=0`` only the start is evaluated.

    `alone` (traced bool): integrate every flight with its own steps even where
    the kernel shares them. `enough` (traced): also stop a flight once its
    Gauss-Newton correction would gain less than this fraction of its sum of
    squares (0: never), for a first pass that a polish will finish. `release`
    (traced): end the loop once no more than this fraction of the members is still
    active (their status stays max-iterations), so that a few slow flights do not
    hold a whole block; the caller resumes them together.

    Returns a dict of arrays with leading axis B: ``theta`` (final or best
    iterate), ``residuals``, ``jacobian`` (with respect to theta), ``status``
    (index into `STATUS`), ``iterations`` and ``start_ok``.
    """
    start, fixed, data = members.start, members.fixed, members.data
    b, p = start.shape
    m = data.mask[0].size
    ones = jnp.ones(b, bool)
    state = dict(
        k=jnp.asarray(0), u=jnp.zeros_like(start), r=jnp.zeros((b, m)), jac=jnp.zeros((b, m, p)),
        loss=jnp.full(b, jnp.inf), lam=jnp.ones(b), ceiling=jnp.ones(b), nu=jnp.full(b, 2.0), active=ones,
        good=ones, status=jnp.full(b, _MAX_ITERATIONS), iterations=jnp.zeros(b, int), scale=jnp.ones_like(start),
        start=start, fixed=fixed, data=data,
    )

    def cond(s):
        still = jnp.sum(s["active"])
        return (s["k"] <= max_iterations) & (still > 0) & ((s["k"] == 0) | (still > release * b))

    def small(correction, s):  # in scaled unknowns: theta = start + scale * u
        theta = jnp.abs(s["start"] + s["scale"] * s["u"])
        return jnp.all(jnp.abs(correction) <= kernel.atol + kernel.rtol * theta / s["scale"], axis=1)

    def first(s, r, jac, ok):
        """The start evaluated: scales, and members that cannot start set aside."""
        good = ok & jnp.all(jnp.isfinite(jac), axis=(1, 2))
        scale = _column_scale(jac)
        jac = jnp.where(good[:, None, None], jac * scale[:, None, :], 0.0)
        r = jnp.where(good[:, None], r, 0.0)
        _, _, largest = _steps(jac, r, jnp.zeros(b))
        # From now on a member whose start fails is evaluated at a good member's
        # point (results ignored), so that its failure cannot spoil every evaluation.
        index = jnp.where(good, jnp.arange(b), jnp.argmax(good))
        d = s["data"]
        data_e = eqx.tree_at(lambda d: (d.x, d.constants, d.knots, d.splines), d,
                             (d.x[index], d.constants[index], d.knots[index], d.splines[index]))
        return dict(
            s, k=s["k"] + 1, r=r, jac=jac, loss=jnp.where(good, 0.5 * jnp.sum(r**2, axis=1), jnp.inf),
            # A polish starts at a solution: nearly undamped, or weak directions crawl.
            lam=jnp.where(alone, 1e-9, 1e-3) * jnp.maximum(largest, 1e-12) ** 2, ceiling=1e16 * jnp.maximum(largest, 1e-12) ** 2,
            active=good, good=good, status=jnp.where(good, _MAX_ITERATIONS, _START_FAILED), scale=scale,
            start=s["start"][index], fixed=s["fixed"][index], data=data_e,
        )

    def step(s, delta, done, floor, r_t, j_t, ok_t):
        """One correction per active member: accept or reject, adapt the damping."""
        u, r, jac, loss, lam, nu = s["u"], s["r"], s["jac"], s["loss"], s["lam"], s["nu"]
        active = s["active"] & ~done
        j_t = j_t * s["scale"][:, None, :]
        loss_t = jnp.where(ok_t & jnp.all(jnp.isfinite(j_t), axis=(1, 2)), 0.5 * jnp.sum(r_t**2, axis=1), jnp.inf)
        if kernel.damped:
            accept = active & (loss_t < loss)
            predicted = loss - 0.5 * jnp.sum((r + jnp.einsum("bmp,bp->bm", jac, delta)) ** 2, axis=1)
            rho = (loss - loss_t) / jnp.where(predicted > 0, predicted, 1.0)
            shrink = jnp.maximum(1 / 3, 1 - (2 * jnp.clip(rho, 0, 1) - 1) ** 3)  # Nielsen's update
            lam = jnp.where(accept, lam * shrink, jnp.where(active, lam * nu, lam))
            nu = jnp.where(accept, 2.0, jnp.where(active, 2 * nu, nu))
            # At the noise floor, a step that no longer lowers the sum of squares
            # beyond rounding ends the fit; rejections without end (damping past
            # every useful step) elsewhere mean divergence.
            done = done | (active & floor & (loss - loss_t <= 1e-14 * loss))
            diverged = active & ~accept & ~floor & (lam > s["ceiling"])
        else:
            accept = active & jnp.isfinite(loss_t)
            diverged = active & ~accept

        def pick(new, old):
            return jnp.where(accept.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)

        return dict(
            s, k=s["k"] + 1, u=pick(u + delta, u), r=pick(r_t, r), jac=pick(j_t, jac), loss=pick(loss_t, loss),
            lam=lam, nu=nu, active=active & ~diverged & ~done, iterations=s["iterations"] + active,
            status=jnp.where(done, _CONVERGED, jnp.where(diverged, _DIVERGED, s["status"])),
        )

    def body(s):
        starting = s["k"] == 0
        damped, gauss_newton, _ = _steps(s["jac"], s["r"], s["lam"] if kernel.damped else jnp.zeros(b))
        # What the Gauss-Newton correction would gain: k standard errors away from
        # the minimum, gain / loss ~ k^2 / (n - p).
        gain = s["loss"] - 0.5 * jnp.sum((s["r"] + jnp.einsum("bmp,bp->bm", s["jac"], gauss_newton)) ** 2, axis=1)
        done = ~starting & s["active"] & (small(gauss_newton, s) | (gain < enough * s["loss"]))
        floor = gain <= FLOOR * s["loss"] + kernel.atol**2
        delta = jnp.where((s["active"] & ~done)[:, None], damped if kernel.damped else gauss_newton, 0.0)
        point = jnp.where(starting, s["start"], s["start"] + s["scale"] * (s["u"] + delta))
        r_t, j_t, ok_t = _evaluate(kernel, point, s["fixed"], slots, s["data"], alone)
        return jax.lax.cond(starting, lambda: first(s, r_t, j_t, ok_t), lambda: step(s, delta, done, floor, r_t, j_t, ok_t))

    final = jax.lax.while_loop(cond, body, state)
    good, scale = final["good"], final["scale"]
    return dict(
        theta=jnp.where(good[:, None], final["start"] + scale * final["u"], start),
        residuals=final["r"],
        jacobian=final["jac"] / scale[:, None, :],
        status=final["status"],
        iterations=final["iterations"],
        start_ok=good,
    )


@functools.lru_cache(maxsize=None)
def _compiled(kernel: Kernel, devices: tuple):
    """The jitted batch solve for `kernel`, and for a multi-process run its version
    sharded over the global `devices` (``jax.shard_map`` over a
    ``Mesh(devices, ("flights",))``, ``PartitionSpec("flights")``)."""
    block = functools.partial(solve_members, kernel)
    if len(devices) == 1 or jax.process_count() == 1:
        return jax.jit(block), None
    mesh = Mesh(np.array(devices), ("flights",))
    spec, replicated = PartitionSpec("flights"), PartitionSpec()
    mapped = jax.shard_map(block, mesh=mesh, in_specs=(replicated, spec, replicated, replicated, replicated, replicated),
                           out_specs=spec, check_vma=False)
    return jax.jit(mapped), NamedSharding(mesh, spec)


#: The shared-step pass stops a flight once its remaining Gauss-Newton gain is
#: below this fraction of its sum of squares (~4e-3 standard errors from the
#: minimum); the per-flight polish then needs one or two Gauss-Newton steps.
POLISH_FROM = 1e-6
#: The polish stops a flight once its Gauss-Newton gain is below this fraction of
#: its sum of squares (~1e-6 standard errors), within `POLISH_ITERATIONS`.
POLISH_TO = 1e-13
POLISH_ITERATIONS = 6
#: A chunk ends once no more than this fraction of its flights is still iterating;
#: those are resumed together afterwards (a few slow flights would otherwise keep
#: every flight of their chunk iterating: a vmapped loop runs to its slowest member).
RELEASE = 1 / 32


def run_members(kernel: Kernel, members: Members, slots, *, max_iterations: int = 100, devices=None,
                polish: bool = True, release: float = 0.0) -> dict:
    """`solve_members` compiled (and sharded over `devices`), results as NumPy.

    With shared steps the integrations of a block interact at the level of the
    integrator's tolerance, which blurs the last digits of the minimum: the shared
    pass then stops near the minimum (`POLISH_FROM`) and a per-flight polish, from
    there, finishes every flight with its own steps so that results match single
    fits (`polish=False` skips it and keeps the shared pass strict).

    The member count must be a multiple of the device count; each device fits an
    equal block. In a multi-process run (``jax.process_count() > 1``) `members`
    are this process's members, all processes run one program sharded over the
    global devices and must call with the same shapes; results are this process's.
    """
    devices = tuple(devices or jax.devices())
    function, sharding = _compiled(kernel, devices)
    slots = tuple(jnp.asarray(s) for s in slots)

    def call(members, iterations, alone, enough, release=0.0):
        arguments = tuple(jnp.asarray(a) for a in (iterations, alone, enough, release))
        if sharding is not None:  # several processes: one global program
            members = jax.tree.map(lambda a: jax.make_array_from_process_local_data(sharding, np.asarray(a)), members)
            out = function(arguments[0], members, slots, *arguments[1:])
            return {k: _local(v) for k, v in out.items()}
        # One process: every device gets its block of members as its own call; the
        # calls are dispatched asynchronously and run side by side. (One shard_map
        # program over several CPU host devices deadlocked here from ~64 flights per
        # device: jax 0.10.2, XLA CPU.)
        size = members.start.shape[0] // len(devices)
        parts = []
        for i, device in enumerate(devices):
            part = jax.tree.map(lambda a: jax.device_put(a[i * size:(i + 1) * size], device), members)
            placed = jax.device_put((arguments, slots), device)
            parts.append(function(placed[0][0], part, placed[1], *placed[0][1:]))
        return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}

    polishing = kernel.shared_steps and polish and max_iterations > 0
    out = call(members, max_iterations, False, POLISH_FROM if polishing else 0.0, release)
    if not polishing:
        return out
    restart = np.where(out["start_ok"][:, None], out["theta"], np.asarray(members.start))
    polished = call(eqx.tree_at(lambda m: m.start, members, jnp.asarray(restart)), POLISH_ITERATIONS, True, POLISH_TO)
    better = out["start_ok"] & (out["status"] == _CONVERGED) & (polished["status"] == _CONVERGED)
    merged = {k: np.where(better.reshape((-1,) + (1,) * (v.ndim - 1)), polished[k], v) for k, v in out.items()}
    merged["iterations"] = out["iterations"] + np.where(better, polished["iterations"], 0)
    return merged


def _local(array) -> np.ndarray:
    """This process's rows of a global array sharded along axis 0, in order."""
    if jax.process_count() == 1:
        return np.asarray(array)
    shards = sorted(array.addressable_shards, key=lambda s: s.index[0].start or 0)
    return np.concatenate([np.asarray(s.data) for s in shards])


# ----------------------------------------------------------------------------------------
# Host side: members from flights, starting values
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Plan:
    """The template layout shared by every flight, and per-flight fixed values."""

    model: Model
    layout: Layout  # of one flight called "flight"
    free_bases: tuple[str, ...]
    fixed_bases: tuple[str, ...]
    fixed_values: np.ndarray  # (N, q)
    integrator: Integrator


_TEMPLATE = "flight"


def _plan(model, n_flights, fix, free, integrator) -> _Plan:
    fix = dict(fix or {})
    for name in fix:
        base, flight = split_name(name)
        if flight is not None:
            raise ParameterError(f"fix {name!r}: fit_batch fixes by base name; give an array of per-flight values")
    layout = Layout.build(model, (_TEMPLATE,), fix={k: 0.0 for k in fix}, free=free)
    free_bases = tuple(layout.base[n] for n in layout.free)
    fixed_bases = tuple(layout.base[n] for n in layout.fixed)
    columns = []
    for name, base in zip(layout.fixed, fixed_bases):
        value = fix.get(base, layout.fixed[name])
        columns.append(_per_flight_values(value, n_flights, f"fix {base!r}"))
    fixed_values = np.stack(columns, axis=1) if columns else np.zeros((n_flights, 0))
    return _Plan(model, layout, free_bases, fixed_bases, fixed_values, integrator or Integrator())


def _per_flight_values(value, n, what) -> np.ndarray:
    array = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if array is None or array.ndim > 1 or (array.ndim == 1 and array.size != n):
        raise ParameterError(f"{what}: expected a number or {n} per-flight values")
    if not np.all(np.isfinite(array)):
        raise ParameterError(f"{what}: values must be finite")
    return np.broadcast_to(array, (n,)).astype(float)


def _guess_table(guess, plan: _Plan, names: Sequence[str]) -> np.ndarray:
    """``(N, p)`` user guesses over the free unknowns (NaN = not guessed)."""
    n = len(names)
    table = np.full((n, len(plan.free_bases)), np.nan)
    if guess is None:
        return table
    if hasattr(guess, "columns") and hasattr(guess, "reindex"):  # a DataFrame indexed by flight
        frame = guess.reindex(list(names))
        guess = {c: frame[c].to_numpy(dtype=float) for c in frame.columns}
    position = {b: i for i, b in enumerate(plan.free_bases)}
    index = {name: i for i, name in enumerate(names)}
    bracketed = []
    for given, value in dict(guess).items():
        base, flight = split_name(given)
        if base not in plan.model.parameters:
            raise ParameterError(f"guess {given!r}: unknown parameter for model {plan.model.name!r}")
        if base in plan.fixed_bases:
            raise ParameterError(f"guess {given!r}: {base} is fixed")
        if base not in position:
            continue
        if flight is None:
            values = np.asarray(value, dtype=float)
            if values.ndim > 1 or (values.ndim == 1 and values.size != n):
                raise ParameterError(f"guess {given!r}: expected a number or {n} per-flight values")
            table[:, position[base]] = np.broadcast_to(values, (n,))
        else:
            if flight not in index:
                raise ParameterError(f"guess {given!r}: no flight {flight!r}")
            bracketed.append((index[flight], position[base], float(value)))
    for i, j, v in bracketed:  # a bracketed guess beats a base-name guess
        table[i, j] = v
    return table


def _stacked(plan: _Plan, flights, n_stations: int, n_knots: int) -> FlightArrays:
    """Every flight stacked (NumPy), padded to `n_stations` and `n_knots`."""
    data = _pad_data(stack_flights(plan.model, flights), n_stations, n_knots)
    return FlightArrays(*(np.asarray(a) for a in (data.x, data.measured, data.mask, data.constants, data.knots,
                                                   data.splines)))


def _members(plan: _Plan, stacked: FlightArrays, starts: np.ndarray, rows: np.ndarray) -> Members:
    """Members (one flight each) for the flights `rows` of `stacked`, from `starts`."""
    data = FlightArrays(*(jnp.asarray(a[rows][:, None]) for a in (stacked.x, stacked.measured, stacked.mask,
                                                                  stacked.constants, stacked.knots, stacked.splines)))
    return Members(jnp.asarray(starts), jnp.asarray(plan.fixed_values[rows]), data)


def _pad_data(data: FlightArrays, n_stations: int, n_knots: int) -> FlightArrays:
    """Pad stations (repeating the last, unmeasured) and profile knots to common sizes."""
    x, measured, mask = (np.asarray(a) for a in (data.x, data.measured, data.mask))
    extra = n_stations - x.shape[1]
    if extra > 0:
        x = np.concatenate([x, np.repeat(x[:, -1:], extra, axis=1)], axis=1)
        measured = np.concatenate([measured, np.zeros(measured.shape[:1] + (extra,) + measured.shape[2:])], axis=1)
        mask = np.concatenate([mask, np.zeros(mask.shape[:1] + (extra,) + mask.shape[2:])], axis=1)
    knots, splines = np.asarray(data.knots), np.asarray(data.splines)
    extra = n_knots - knots.shape[2]
    if extra > 0:
        last = knots[:, :, -1:]
        knots = np.concatenate([knots, last + np.arange(1, extra + 1) * np.maximum(1.0, np.abs(last))], axis=2)
        a, b, c, d = np.moveaxis(splines[:, :, -1], -1, 0)
        h = knots[:, :, -1] - knots[:, :, -2]
        end = np.zeros(splines.shape[:2] + (extra, 4))
        end[..., 0] = (a + h * (b + h * (c + h * d)))[..., None]  # constant continuation, as `padded_spline`
        splines = np.concatenate([splines, end], axis=2)
    return FlightArrays(jnp.asarray(x), jnp.asarray(measured), jnp.asarray(mask), data.constants,
                        jnp.asarray(knots), jnp.asarray(splines))


def _check_flights(plan: _Plan, flights):
    """The per-flight checks of `Problem.build`, for every flight at once."""
    model, p = plan.model, len(plan.free_bases)
    for flight in flights:
        counts = []
        for channel in model.channel_names:
            if channel not in flight.columns:
                raise DataError(f"flight {flight.name!r}: model {model.name!r} needs the measured channel "
                                f"{channel!r}, which the data lacks (columns: {', '.join(flight.columns) or 'none'})")
            given = int(np.count_nonzero(np.isfinite(flight.columns[channel])))
            if given == 0:
                raise DataError(f"flight {flight.name!r}: channel {channel!r} is not measured at any station")
            counts.append(given)
        if sum(counts) <= p:
            raise DataError(f"flight {flight.name!r}: {sum(counts)} measured values for {p} unknowns: "
                            "need more stations than unknowns")
    for channel in model.channel_names:
        state = model.channels.get(channel) if isinstance(model.channels, Mapping) else None
        if model.units.get(f"{state}0") != "deg":
            continue
        largest = max(float(np.nanmax(np.abs(f.columns[channel]))) for f in flights)
        if 0 < largest < 1.0:
            warnings.warn(f"channel {channel!r}: every value is below 1 (largest {largest:.3g}); radians? "
                          f"model {model.name!r} expects degrees", UnitsWarning, stacklevel=3)


def _single_start(plan: _Plan, flight, fixed_row, guess_row) -> np.ndarray:
    """The starting values `freeflight.fit` would use for this one flight."""
    fix = {b: float(v) for b, v in zip(plan.fixed_bases, fixed_row)}
    free = [b for b in plan.free_bases if b in plan.model.held]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnitsWarning)
        problem = Problem.build(plan.model, [flight], fix=fix, free=free, integrator=plan.integrator)
    guess = {b: v for b, v in zip(plan.free_bases, guess_row) if np.isfinite(v)}
    values = problem.starting_values(guess)
    by_base = {problem.layout.base[n]: v for n, v in zip(problem.free, values)}
    return np.array([by_base[b] for b in plan.free_bases])


def _extrapolated(x, values, points=3):
    """`_start.extrapolate_to_origin` for rows of `values` at common stations `x`."""
    x, values = x[:points], values[:, :points]
    if len(x) == 1 or x[0] == 0:
        return values[:, 0].copy()
    design = np.stack([x, np.ones_like(x)], axis=1)
    coefficients = np.linalg.lstsq(design, values.T, rcond=None)[0]
    return coefficients[1]


def _linear_operator(function, n):
    """The matrix of a linear map of ``(n,)`` vectors, by applying it to the basis."""
    return np.stack([function(np.eye(n)[k]) for k in range(n)], axis=1)


def _pitch_cubic_candidates(plan: _Plan, x, alpha, fixed: dict) -> list[dict]:
    """`_start.pitch_cubic_start`'s Eq. A2 candidates (full and linear) for many
    flights at common stations `x` with every alpha measured, vectorised.

    Returns ``[{base: (B,) values}]``; NaN where a candidate is unusable (C3 <= 0).
    """
    grid, _ = _fair(x, np.zeros_like(x))
    fairing = _linear_operator(lambda y: _fair(x, y)[1], len(x))  # the spline fairing is linear
    faired = alpha @ fairing.T  # (B, G)
    at = np.searchsorted(grid, x)
    cumulative = lambda v: np.concatenate(  # noqa: E731
        [np.zeros((v.shape[0], 1)), np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * np.diff(grid), axis=1)], axis=1)
    i1, i3 = cumulative(faired), cumulative(faired**3)
    columns = {"C1": -i1[:, at], "C2": -i3[:, at] / 3, "C3": -cumulative(i1)[:, at], "C4": -cumulative(i3)[:, at]}
    candidates = [_eq_a2_batch(plan, x, alpha, columns, fixed)]
    if not {"C2", "C4"} <= set(fixed):
        linear = {**fixed, "C2": np.zeros(len(alpha)), "C4": np.zeros(len(alpha))}
        candidates.append(_eq_a2_batch(plan, x, alpha, columns, linear))
    return candidates


def _eq_a2_batch(plan, x, alpha, columns, fixed):
    b = len(alpha)
    coefficients = ("C1", "C2", "C3", "C4")
    free = [c for c in coefficients if c not in fixed]
    known = sum((fixed[c][:, None] * columns[c] for c in coefficients if c in fixed), np.zeros_like(alpha))
    design = np.concatenate([np.ones((b, len(x), 1)), np.broadcast_to((x - x[0])[None, :, None], (b, len(x), 1)),
                             np.stack([columns[c] for c in free], axis=2)], axis=2)
    norms = np.linalg.norm(design, axis=1, keepdims=True)
    norms = np.where(norms > 0, norms, 1.0)
    q, rr = np.linalg.qr(design / norms)
    with np.errstate(all="ignore"):
        rhs = np.einsum("bsk,bs->bk", q, alpha - known)
        try:
            solution = np.linalg.solve(rr, rhs[..., None])[..., 0] / norms[:, 0, :]
        except np.linalg.LinAlgError:
            solution = np.stack([np.linalg.lstsq(r_, h_, rcond=None)[0] for r_, h_ in zip(rr, rhs)]) / norms[:, 0, :]
    values = {c: fixed.get(c, None) for c in coefficients}
    for k, c in enumerate(free):
        values[c] = solution[:, 2 + k]
    a1, k = solution[:, 0], solution[:, 1]
    usable = np.isfinite(solution).all(axis=1) & (values["C3"] > 0)
    da1 = k - values["C1"] * a1 - values["C2"] * a1**3 / 3
    state = _carry_back_batch(plan.model, np.stack([values[c] for c in coefficients], 1), np.stack([a1, da1], 1),
                              float(x[0]))
    out = {c: np.where(usable, values[c], np.nan) for c in coefficients if c not in fixed}
    out["alpha0"] = np.where(usable, state[:, 0], np.nan)
    out["dalpha0"] = np.where(usable, state[:, 1], np.nan)
    return out


#: Fixed RK4 steps carrying the Eq. A2 state from the first station back to x = 0.
CARRY_BACK_STEPS = 64


@functools.partial(jax.jit, static_argnums=0)
def _carry_back_jit(model, coefficients, y1, x1):
    """Classical RK4 from x1 to 0 for every flight: the first station is close to
    x = 0 (a fraction of a period), where 64 steps are accurate to ~1e-10, and a
    fixed-step loop compiles in a fraction of the time of an adaptive solve."""
    h = -x1 / CARRY_BACK_STEPS

    def f(s, y):
        def one(c, y):
            d = model.vector_field(s, dict(zip(model.states, y)), dict(zip(model.coefficients, c)), {})
            return jnp.stack([jnp.asarray(d[n], dtype=y.dtype) for n in model.states])

        return jax.vmap(one)(coefficients, y)

    def rk4(i, y):
        s = x1 + i * h
        k1 = f(s, y)
        k2 = f(s + h / 2, y + h / 2 * k1)
        k3 = f(s + h / 2, y + h / 2 * k2)
        k4 = f(s + h, y + h * k3)
        return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return jax.lax.fori_loop(0, CARRY_BACK_STEPS, rk4, y1)


def _carry_back_batch(model, coefficients, y1, x1):
    """`_start.carry_back` for many flights (the state at x1 where it fails)."""
    if x1 == 0:
        return y1
    safe = np.where(np.isfinite(coefficients), coefficients, 0.0)
    y = np.asarray(_carry_back_jit(model, jnp.asarray(safe), jnp.asarray(np.nan_to_num(y1)), jnp.asarray(x1)))
    return np.where(np.isfinite(y).all(axis=1, keepdims=True), y, y1)


def _batched_starts(plan: _Plan, flights, rows, guess: np.ndarray, members_of, rank) -> np.ndarray | None:
    """Starting values for flights `rows` without calling the model's heuristic per
    flight, or None when no vectorised heuristic applies.

    `pitch-cubic`: the Eq. A2 candidates vectorised, each flight starting from the
    candidate that simulates closest to its data (as `Problem.starting_values`
    does; the single fit's third candidate, a frequency search, is left to the
    rescue round because it costs ~35 ms per flight).
    """
    model = plan.model
    if model.start is not pitch_cubic_start:
        return None
    group = [flights[i] for i in rows]
    x = group[0].x
    if not all(f.n_stations == len(x) and np.array_equal(f.x, x) for f in group):
        return None
    alpha = np.stack([f.columns["alpha"] for f in group])
    if not np.all(np.isfinite(alpha)) or len(x) < 3:
        return None
    fixed = {b: plan.fixed_values[rows, j] for j, b in enumerate(plan.fixed_bases)}
    candidates = _pitch_cubic_candidates(plan, x, alpha, fixed)
    defaults = {"alpha0": _extrapolated(x, alpha)}
    tables = []
    for candidate in candidates:
        table = guess.copy()
        for j, base in enumerate(plan.free_bases):
            fill = candidate.get(base)
            if fill is None:
                fill = defaults.get(base, np.full(len(rows), model.held.get(base, 0.0)))
            table[:, j] = np.where(np.isfinite(table[:, j]), table[:, j], fill)
            fallback = defaults.get(base, np.full(len(rows), model.held.get(base, 0.0)))
            table[:, j] = np.where(np.isfinite(table[:, j]), table[:, j], fallback)
        tables.append(table)
    if len(tables) == 1:
        return tables[0]
    ssr = []
    for table in tables:  # the batch program itself, stopped after the start
        out = rank(members_of(table))
        ssr.append(np.where(out["start_ok"], np.sum(out["residuals"] ** 2, axis=1), np.inf))
    best = np.argmin(np.stack(ssr), axis=0)
    return np.stack(tables)[best, np.arange(len(rows))]


# ----------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------


def _readonly(array, dtype=float) -> np.ndarray:
    array = np.array(array, dtype=dtype)
    array.flags.writeable = False
    return array


@dataclasses.dataclass(frozen=True)
class BatchFlight:
    """One flight of a `BatchResult`: ``values``/``stderr`` by base name (NaN when
    the fit did not converge; the best iterate is in ``best``)."""

    name: str
    converged: bool
    status: str
    message: str
    iterations: int
    sd: float
    n_observations: int
    values: Mapping[str, float]
    stderr: Mapping[str, float]
    best: Mapping[str, float]
    fixed: Mapping[str, float]


@dataclasses.dataclass(frozen=True, eq=False)
class BatchResult:
    """The outcome of `fit_batch`: one independent fit per flight, as arrays.

    Row i of every array is flight ``flights[i]``; columns follow `free` (base
    names: ``C1``, ``alpha0``, ...).

    - `values`, `stderr` ``(N, p)``: estimates and standard errors
      (sqrt of the diagonal of ``sd^2 (J^T J)^-1``); NaN for a flight that did not
      converge, and stderr NaN for a combination its data cannot determine.
    - `best` ``(N, p)``: the best iterate of every flight (the start for
      ``"start-failed"``), for diagnosis and restarts.
    - `start` ``(N, p)``: the starting values used.
    - `covariance` ``(N, p, p)``: NaN where not converged.
    - `converged` ``(N,)`` bool, `status` (``"converged"``, ``"max-iterations"``,
      ``"diverged"``, ``"start-failed"``), `iterations` ``(N,)`` (solver steps),
      `sd` ``(N,)`` (sqrt(SSR / (n - p)) at the best iterate, deg), `n_observations`.
    - `fixed`: ``{base: (N,) values}`` of the fixed parameters.
    - `info`: how the batch ran (seconds, chunks, devices, step sharing, rescues).
    """

    model: Model
    flights: tuple[str, ...]
    free: tuple[str, ...]
    values: np.ndarray
    stderr: np.ndarray
    best: np.ndarray
    start: np.ndarray
    covariance: np.ndarray
    converged: np.ndarray
    status: tuple[str, ...]
    iterations: np.ndarray
    sd: np.ndarray
    n_observations: np.ndarray
    fixed: Mapping[str, np.ndarray]
    info: Mapping[str, object]

    def __len__(self) -> int:
        return len(self.flights)

    def __getitem__(self, name: str) -> BatchFlight:
        """The record of flight `name` (or of row `name` when an int)."""
        if isinstance(name, (int, np.integer)):
            i = int(name)
        else:
            try:
                i = self._index[name]
            except KeyError:
                raise ParameterError(f"no flight {name!r} in this batch") from None
        row = lambda a: types.MappingProxyType({b: float(v) for b, v in zip(self.free, a[i])})  # noqa: E731
        return BatchFlight(
            name=self.flights[i], converged=bool(self.converged[i]), status=self.status[i],
            message=_MESSAGES[self.status[i]], iterations=int(self.iterations[i]), sd=float(self.sd[i]),
            n_observations=int(self.n_observations[i]), values=row(self.values), stderr=row(self.stderr),
            best=row(self.best), fixed=types.MappingProxyType({b: float(v[i]) for b, v in self.fixed.items()}),
        )

    @functools.cached_property
    def _index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.flights)}

    def value(self, base: str) -> np.ndarray:
        """``(N,)`` estimates of `base` (NaN where not converged)."""
        if base not in self.free:
            raise ParameterError(f"{base!r} is not a free unknown of this batch (free: {', '.join(self.free)})")
        return self.values[:, self.free.index(base)]

    @property
    def n_converged(self) -> int:
        return int(np.count_nonzero(self.converged))

    def summary(self) -> str:
        """A Markdown summary: counts by status, and the spread of every estimate
        over the converged flights."""
        n, seconds = len(self), float(self.info.get("seconds", float("nan")))
        lines = [f"# Batch fit: {self.model.name}, {n} flights", ""]
        lines.append(f"- converged: {self.n_converged} of {n}"
                     + "".join(f"; {s}: {c}" for s, c in self._counts().items() if s != "converged"))
        if math.isfinite(seconds) and seconds > 0:
            lines.append(f"- time: {seconds:.2f} s ({n / seconds:.0f} fits/s)")
        ok = self.converged
        if ok.any():
            lines.append(f"- iterations: median {np.median(self.iterations[ok]):.0f}, max {self.iterations[ok].max()}")
            lines.append(f"- sd (deg): median {np.median(self.sd[ok]):.4g}, max {np.max(self.sd[ok]):.4g}")
            lines += ["", "| parameter | mean | std over flights | median | median stderr |", "|---|---|---|---|---|"]
            for j, base in enumerate(self.free):
                v, e = self.values[ok, j], self.stderr[ok, j]
                lines.append(f"| {base} | {np.mean(v):.6g} | {np.std(v):.3g} | {np.median(v):.6g} | "
                             f"{np.nanmedian(e) if np.isfinite(e).any() else float('nan'):.3g} |")
        failed = [name for name, c in zip(self.flights, ok) if not c]
        if failed:
            shown = ", ".join(failed[:10]) + (f", ... ({len(failed)} in all)" if len(failed) > 10 else "")
            lines += ["", f"Not converged: {shown}"]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def _counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for s in self.status:
            counts[s] = counts.get(s, 0) + 1
        return counts

    def to_dataframe(self):
        """One row per flight: status, iterations, sd, every value and its stderr."""
        import pandas as pd

        frame = pd.DataFrame({"flight": list(self.flights), "converged": self.converged, "status": list(self.status),
                              "iterations": self.iterations, "sd": self.sd, "n_observations": self.n_observations})
        for j, base in enumerate(self.free):
            frame[base] = self.values[:, j]
            frame[f"{base}_stderr"] = self.stderr[:, j]
        for base, values in self.fixed.items():
            frame[base] = values
        return frame.set_index("flight")

    def to_dict(self) -> dict:
        """JSON-ready: the model, the free names, and one entry per flight (NaN as None)."""
        clean = lambda v: None if not math.isfinite(v) else v  # noqa: E731
        flights = []
        for i, name in enumerate(self.flights):
            flights.append({
                "flight": name, "converged": bool(self.converged[i]), "status": self.status[i],
                "iterations": int(self.iterations[i]), "sd": clean(float(self.sd[i])),
                "n_observations": int(self.n_observations[i]),
                "values": {b: clean(float(v)) for b, v in zip(self.free, self.values[i])},
                "stderr": {b: clean(float(v)) for b, v in zip(self.free, self.stderr[i])},
                "best": {b: clean(float(v)) for b, v in zip(self.free, self.best[i])},
                "fixed": {b: float(v[i]) for b, v in self.fixed.items()},
            })
        info = {k: v for k, v in self.info.items() if isinstance(v, (int, float, str, bool, list, tuple))}
        return {"model": self.model.name, "free": list(self.free), "n_flights": len(self),
                "n_converged": self.n_converged, "info": info, "flights": flights}

    def to_json(self, path=None, *, indent: int = 2) -> str:
        """`to_dict` as JSON text, also written to `path` when given."""
        text = json.dumps(self.to_dict(), indent=indent)
        if path is not None:
            from ._io import write_text_atomic

            write_text_atomic(path, text + "\n")
        return text


def _statistics(outputs: dict, mask: np.ndarray, n_free: int):
    """sd, covariance and standard errors of every member (NumPy, batched)."""
    residuals, jacobian = outputs["residuals"], outputs["jacobian"]
    n_obs = mask.reshape(len(mask), -1).sum(axis=1).astype(int)
    ssr = np.sum(residuals**2, axis=1)
    sd = np.sqrt(ssr / np.maximum(n_obs - n_free, 1))
    sd = np.where(outputs["start_ok"], sd, np.nan)
    with np.errstate(all="ignore"):
        norms = np.linalg.norm(jacobian, axis=1, keepdims=True)
        norms = np.where(np.isfinite(norms) & (norms > 0), norms, 1.0)
        _, s, vt = np.linalg.svd(np.nan_to_num(jacobian / norms), full_matrices=False)
        keep = s > RANK_TOLERANCE * s[:, :1]
        inverse = np.einsum("bkp,bk,bkq->bpq", vt, np.where(keep, 1.0 / np.where(keep, s, 1.0) ** 2, 0.0), vt)
        covariance = sd[:, None, None] ** 2 * inverse / (norms[:, 0, :, None] * norms[:, 0, None, :])
        undetermined = np.einsum("bk,bkp->bp", ~keep, np.abs(vt) > 0.1) > 0
        stderr = np.where(undetermined, np.nan, np.sqrt(np.clip(np.diagonal(covariance, axis1=1, axis2=2), 0, None)))
    return sd, covariance, stderr, n_obs


# ----------------------------------------------------------------------------------------
# fit_batch
# ----------------------------------------------------------------------------------------


def _groups(stations: list, multiple: int, smallest: int = 8) -> list:
    """Chunking keys: flights with identical stations group together (one step
    sequence); flights whose stations few others share are pooled (own steps)."""
    counts: dict = {}
    for key in stations:
        counts[key] = counts.get(key, 0) + 1
    return [key if counts[key] >= max(smallest, multiple) else b"" for key in stations]


def _chunks(order: np.ndarray, groups: list, chunk: int):
    """Split `order` (flight indices sorted by group) into runs of at most `chunk`
    flights of one group."""
    out, begin = [], 0
    while begin < len(order):
        end = begin
        while end < len(order) and end - begin < chunk and groups[order[end]] == groups[order[begin]]:
            end += 1
        out.append(order[begin:end])
        begin = end
    return out


def _padded_size(n: int, chunk: int, multiple: int) -> int:
    """The one member count of every compiled call of a batch of `n` flights:
    `chunk`, or for a smaller batch the next power of two; a multiple of
    `multiple`. Remainders, stragglers and rescues are padded to it, so that one
    program (per step-sharing mode) serves the whole batch."""
    size = min(chunk, 1 << max(int(n - 1).bit_length(), 0))
    return max(multiple, -(-size // multiple) * multiple)


def fit_batch(
    model,
    flights,
    *,
    fix: Mapping[str, object] | None = None,
    free: Iterable[str] = (),
    guess=None,
    solver: str = "levenberg-marquardt",
    integrator: Integrator | None = None,
    max_iterations: int = 100,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    progress: Callable[[int, int], None] | None = None,
    shared_steps: bool | None = None,
    rescue: bool = True,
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
      names as columns; a guess always overrides the data-based start.
    - `solver`: ``"levenberg-marquardt"`` (default; ``"auto"`` is the same) or
      ``"gauss-newton"`` (the paper's undamped corrections).
    - `integrator`: solver and tolerances of the integration (`Integrator`).
    - `max_iterations`: solver steps per flight.
    - `chunk_size`: flights per compiled call and device (default 128 on a CPU,
      8192 on an accelerator); memory grows linearly with it.
    - `devices`: devices to shard each chunk over (default ``jax.devices()``).
    - `progress`: called on the host as ``progress(done, total)`` (flights) after
      every chunk.
    - `shared_steps`: share one step sequence among flights with identical
      stations (default: yes where they are identical); False integrates each
      flight with its own steps.
    - `rescue`: refit flights that did not converge from the single-fit starting
      values (`Problem.starting_values`, slower per flight) when the batch used a
      vectorised start.

    **Returns:** a `BatchResult`. Flights that do not converge have NaN `values`
    and their status says why; they never alter the other flights' results.

    Raises `DataError`/`ParameterError` for unusable input (naming the flight).
    """
    from . import models

    began = time.perf_counter()
    model = models.get(model)
    flights = as_flights(flights)
    names = flights.names
    n = len(flights)
    if solver not in ("levenberg-marquardt", "auto", "gauss-newton"):
        raise ParameterError(f"unknown solver {solver!r} for fit_batch; use 'levenberg-marquardt' or 'gauss-newton'")
    if max_iterations < 1:
        raise ParameterError(f"max_iterations must be at least 1, not {max_iterations}")
    plan = _plan(model, n, fix, free, integrator)
    _check_flights(plan, flights)
    guess_table = _guess_table(guess, plan, names)
    layout = plan.layout
    slots = (np.asarray(layout.coefficient_slots), np.asarray(layout.initial_slots))
    devices = tuple(devices or jax.devices())
    if jax.process_count() > 1:
        local = [d for d in devices if d.process_index == jax.process_index()]
        multiple = len(local)
    else:
        multiple = len(devices)
    default = DEFAULT_CHUNK.get(devices[0].platform, DEFAULT_CHUNK_ACCELERATOR)
    chunk = max(1, int(chunk_size or default)) * multiple
    n_stations = max(f.n_stations for f in flights)
    n_knots = max([len(f.profile(p)[0]) for f in flights for p in model.profiles] or [2])
    if jax.process_count() > 1:
        n_stations, n_knots = _agree_on_shapes(n_stations, n_knots)
    stacked = _stacked(plan, flights, n_stations, n_knots)
    stations = [stacked.x[i].tobytes() for i in range(n)]
    groups = _groups(stations, multiple) if shared_steps is not False else [b""] * n
    order = np.array(sorted(range(n), key=lambda i: (groups[i], i)), dtype=int)
    size = _padded_size(n, chunk, multiple)
    pieces = [(rows, size) for rows in _chunks(order, groups, size)]
    if jax.process_count() > 1:
        pieces = _agree_on_pieces(pieces, chunk)

    kernel = Kernel(model, plan.integrator, damped=solver != "gauss-newton")
    outputs: dict[str, np.ndarray] = {}
    start = np.full((n, len(plan.free_bases)), np.nan)
    vectorised = np.zeros(n, bool)
    modes, done = [], 0
    if progress is not None:
        progress(0, n)

    def pad(rows, size):
        return np.concatenate([rows, np.repeat(rows[:1], size - len(rows))]) if len(rows) else np.zeros(size, int)

    def shared_of(rows):
        return bool(shared_steps is not False and len({stations[i] for i in rows}) == 1)

    sharing = [shared_of(pad(rows, size)) for rows, size in pieces]
    if jax.process_count() > 1:  # one program everywhere: share steps only where every process can
        sharing = _agree_on_sharing(sharing)
    current = {"shared": False}

    def run(rows, size, starts_of, shared, budget=max_iterations, release=0.0):
        padded = pad(rows, size)
        current["shared"] = shared
        starts = starts_of(padded)
        out = run_members(dataclasses.replace(kernel, shared_steps=shared), _members(plan, stacked, starts, padded),
                          slots, max_iterations=budget, devices=devices, release=release)
        modes.append("shared-steps" if shared else "per-flight")
        return {k: v[: len(rows)] for k, v in out.items()}, starts[: len(rows)]

    def single_starts(rows):
        cache: dict[int, np.ndarray] = {}
        for i in rows:
            if i not in cache:
                cache[i] = _single_start(plan, flights[i], plan.fixed_values[i], guess_table[i])
        return np.stack([cache[i] for i in rows])

    def batch_starts(rows):
        table = guess_table[rows]
        if np.all(np.isfinite(table)):
            return table
        starts = _batched_starts(plan, flights, rows, table, lambda s: _members(plan, stacked, s, rows),
                                 lambda members: run_members(dataclasses.replace(kernel, shared_steps=current["shared"]),
                                                             members, slots, max_iterations=0, devices=devices,
                                                             polish=False))
        if starts is None:
            return single_starts(rows)
        vectorised[rows] = True
        return starts

    for (rows, size), shared in zip(pieces, sharing):
        out, starts = run(rows, size, batch_starts, shared, release=RELEASE if jax.process_count() == 1 else 0.0)
        for key, value in out.items():
            outputs.setdefault(key, np.zeros((n,) + value.shape[1:], value.dtype))[rows] = value
        start[rows] = starts
        done += len(rows)
        if progress is not None and len(rows):
            progress(done, n)

    # The few slow flights released by their chunks, resumed together from their best
    # iterate (same groups, so shared steps where they were shared).
    released = np.flatnonzero(outputs["start_ok"] & (outputs["status"] == _MAX_ITERATIONS)
                              & (outputs["iterations"] < max_iterations))
    for rows in _chunks(released[np.argsort([groups[i] for i in released], kind="stable")], groups, size):
        budget = int(max_iterations - outputs["iterations"][rows].min())
        out, _ = run(rows, size, lambda padded: outputs["theta"][padded], shared_of(pad(rows, size)), budget=budget)
        used = outputs["iterations"][rows]
        for key, value in out.items():
            outputs[key][rows] = value
        outputs["iterations"][rows] = np.minimum(used + out["iterations"], max_iterations)

    rescued = 0
    retry = np.flatnonzero((outputs["status"] != _CONVERGED) & vectorised) if rescue else np.zeros(0, int)
    if jax.process_count() > 1:  # a rescue round would need every process to agree on it
        retry = retry[:0]
    for rows in _chunks(retry[np.argsort([groups[i] for i in retry], kind="stable")], groups, size):
        out, starts = run(rows, size, single_starts, shared_of(pad(rows, size)))
        better = out["status"] == _CONVERGED
        for key, value in out.items():
            outputs[key][rows[better]] = value[better]
        start[rows[better]] = starts[better]
        rescued += int(better.sum())

    outputs["mask"] = stacked.mask
    sd, covariance, stderr, n_obs = _statistics(outputs, outputs["mask"], len(plan.free_bases))
    converged = outputs["status"] == _CONVERGED
    values = np.where(converged[:, None], outputs["theta"], np.nan)
    stderr = np.where(converged[:, None], stderr, np.nan)
    covariance = np.where(converged[:, None, None], covariance, np.nan)
    seconds = time.perf_counter() - began
    return BatchResult(
        model=model,
        flights=tuple(names),
        free=plan.free_bases,
        values=_readonly(values),
        stderr=_readonly(stderr),
        best=_readonly(outputs["theta"]),
        start=_readonly(start),
        covariance=_readonly(covariance),
        converged=_readonly(converged, bool),
        status=tuple(STATUS[int(s)] for s in outputs["status"]),
        iterations=_readonly(outputs["iterations"], int),
        sd=_readonly(sd),
        n_observations=_readonly(n_obs, int),
        fixed=types.MappingProxyType({b: _readonly(plan.fixed_values[:, j]) for j, b in enumerate(plan.fixed_bases)}),
        info=types.MappingProxyType({
            "seconds": seconds, "fits_per_second": n / seconds if seconds > 0 else float("nan"),
            "chunks": len(pieces), "chunk_size": chunk, "devices": len(devices), "modes": tuple(modes),
            "solver": "gauss-newton" if solver == "gauss-newton" else "levenberg-marquardt",
            "rescued": rescued, "vectorised_start": int(vectorised.sum()),
        }),
    )


def _agree_on_shapes(n_stations: int, n_knots: int) -> tuple[int, int]:
    """The largest station and knot counts of any process (one program shape)."""
    from jax.experimental import multihost_utils

    sizes = np.asarray(multihost_utils.process_allgather(np.array([n_stations, n_knots])))
    return int(sizes[..., 0].max()), int(sizes[..., 1].max())


def _agree_on_sharing(sharing: list) -> list:
    """Share steps in chunk i only where every process's chunk i can."""
    from jax.experimental import multihost_utils

    flags = np.asarray(multihost_utils.process_allgather(np.array(sharing, dtype=np.int32)))
    return [bool(v) for v in flags.reshape(-1, len(sharing)).all(axis=0)]


def _agree_on_pieces(pieces, chunk):
    """Every process runs the same number of chunks of one size (SPMD): pad with
    empty chunks up to the largest count of any process."""
    from jax.experimental import multihost_utils

    most = int(np.max(np.asarray(multihost_utils.process_allgather(np.array([len(pieces)])))))
    pieces = [(rows, chunk) for rows, _ in pieces]
    return pieces + [(np.zeros(0, int), chunk) for _ in range(most - len(pieces))]
