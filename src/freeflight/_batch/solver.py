"""The batched Levenberg-Marquardt loop of `fit_batch`, and its dispatch over devices.

The linearised problems are solved in batch through the SVD of each flight's
scaled Jacobian; damping, acceptance and termination are decided per flight.
Termination: the Gauss-Newton correction of a flight is below
``atol + rtol * |u|`` in scaled unknowns (a unit change of a scaled unknown moves
that flight's residuals by about one degree), which is at least as strict as the
single fit's criterion.

Several devices (``jax.devices()``): each chunk is split along the flight axis into
one equal block per device, and every device solves its block alone (no
communication). In one process each block is one call, made from a thread per
device so that the calls run side by side; across processes
(``jax.distributed.initialize()``) they form one ``jax.shard_map`` program over the
global ``Mesh(devices, ("flights",))`` with ``PartitionSpec("flights")``, each
process passing its own flights and getting their results; see docs/scaling.md.
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._fit import TRUST_REGION
from .._result import RANK_TOLERANCE
from .kernel import Kernel, Members, _evaluate

#: Below the termination tolerances (`kernel.RTOL`, `kernel.ATOL`) the integration's
#: own noise (of the order of its `rtol`, relative) can hide the minimum: a flight
#: whose Gauss-Newton correction would gain less than ``FLOOR * rtol`` of its sum of
#: squares (default 1e-6: ~1e-3 standard errors at 24 stations) and whose step no
#: longer lowers the sum of squares by more than rounding has converged.
FLOOR = 1.0
#: Status names, indexed by the kernel's status codes.
STATUS = ("converged", "max-iterations", "diverged", "start-failed")
_CONVERGED, _MAX_ITERATIONS, _DIVERGED, _START_FAILED = range(4)


def _column_scale(jacobian):
    norms = jnp.linalg.norm(jacobian, axis=1)  # (B, p)
    usable = jnp.isfinite(norms) & (norms > 0)
    return jnp.where(usable, 1.0 / jnp.where(usable, norms, 1.0), 1.0)


def _steps(jacobian, r, lam):
    """Damped (``lam``) and Gauss-Newton corrections from the SVD of ``J`` (B, m, p).

    One SVD per member (`lax.map`), not one batched call: jaxlib's batched LAPACK
    kernels split a batch over XLA's CPU thread pool and block pool threads while
    they wait, so two devices doing so at once (one call per device, side by side)
    deadlocked (jax 0.10.2; 64 members per device on 2 cores). Measured: 0.57 ms
    instead of 0.51 ms for 64 members of 24 x 6."""
    u, s, vt = jax.lax.map(functools.partial(jnp.linalg.svd, full_matrices=False), jacobian)
    projected = jnp.einsum("bmk,bm->bk", u, r)
    usable = s > RANK_TOLERANCE * s[:, :1]
    inverse = jnp.where(usable, 1.0 / jnp.where(usable, s, 1.0), 0.0)
    gauss_newton = -jnp.einsum("bkp,bk->bp", vt, inverse * projected)
    damped = -jnp.einsum("bkp,bk->bp", vt, s / (s**2 + lam[:, None]) * projected)
    return damped, gauss_newton, s[:, 0]


def solve_members(kernel: Kernel, max_iterations, members: Members, slots, release=0.0, n_starts=1):
    """Batched differential corrections of every member from the best of its
    candidate starts ``members.start`` (``(B, K, p)``, or ``(B, p)`` for one).

    Pure JAX (jit/shard_map it). The loop's first `n_starts` passes (traced, at
    most K) evaluate candidate 0, 1, ... of every member and keep, per member, the
    one whose residuals are smallest (the single fit's choice among its
    candidates, made inside one program); every later pass is one
    Levenberg-Marquardt (or Gauss-Newton) step for each active member. One
    evaluation site in the program keeps compilation short. With
    ``max_iterations=0`` only the candidates are evaluated.

    `release` (traced): end the loop once no more than this fraction of the members is still
    active (their status stays max-iterations), so that a few slow flights do not
    hold a whole block; the caller resumes them together.

    Returns a dict of arrays with leading axis B: ``theta`` (final or best
    iterate), ``start`` (the candidate chosen), ``residuals``, ``jacobian`` (with
    respect to theta), ``status`` (index into `STATUS`), ``iterations`` and
    ``start_ok``.
    """
    fixed, data = members.fixed, members.data
    candidates = members.start if members.start.ndim == 3 else members.start[:, None, :]
    b, n_candidates, p = candidates.shape
    start = candidates[:, 0]
    n_starts = jnp.clip(n_starts, 1, n_candidates)
    m = data.mask[0].size
    state = dict(
        k=jnp.asarray(0), u=jnp.zeros_like(start), r=jnp.zeros((b, m)), jac=jnp.zeros((b, m, p)),
        loss=jnp.full(b, jnp.inf), lam=jnp.ones(b), ceiling=jnp.ones(b), active=jnp.ones(b, bool),
        good=jnp.zeros(b, bool), status=jnp.full(b, _MAX_ITERATIONS), iterations=jnp.zeros(b, int),
        scale=jnp.ones_like(start), start=start, chosen=start, fixed=fixed, data=data,
    )

    def cond(s):
        still = jnp.sum(s["active"])
        ranking = s["k"] < n_starts
        return (s["k"] < max_iterations + n_starts) & (still > 0) & (ranking | (still > release * b))

    def small(correction, s):  # in scaled unknowns: theta = start + scale * u
        theta = jnp.abs(s["start"] + s["scale"] * s["u"])
        return jnp.all(jnp.abs(correction) <= kernel.atol + kernel.rtol * theta / s["scale"], axis=1)

    def candidate(s, point, r, jac, ok):
        """Candidate ``k`` (`point`) evaluated: kept where it fits better than those
        before; after the last, `first`."""
        ok = ok & jnp.all(jnp.isfinite(jac), axis=(1, 2))
        loss = jnp.where(ok, 0.5 * jnp.sum(r**2, axis=1), jnp.inf)
        better = loss < s["loss"]

        def pick(new, old):
            return jnp.where(better.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)

        chosen = pick(point, s["start"])
        s = dict(s, r=pick(r, s["r"]), jac=pick(jac, s["jac"]), loss=pick(loss, s["loss"]), good=pick(ok, s["good"]),
                 start=chosen, chosen=chosen)
        return jax.lax.cond(s["k"] == n_starts - 1, first, lambda s: dict(s, k=s["k"] + 1), s)

    def first(s):
        """The chosen start of every member: scales, and members that cannot start set aside."""
        good, r, jac = s["good"], s["r"], s["jac"]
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
            # Damping 1 in scaled unknowns (unit columns), as the single fit's trust
            # region starts.
            lam=jnp.ones(b),
            ceiling=1e16 * jnp.maximum(largest, 1e-12) ** 2,
            active=good, good=good, status=jnp.where(good, _MAX_ITERATIONS, _START_FAILED), scale=scale,
            start=s["start"][index], fixed=s["fixed"][index], data=data_e,
        )

    def step(s, delta, done, floor, r_t, j_t, ok_t):
        """One correction per active member: accept or reject, adapt the damping."""
        u, r, jac, loss, lam = s["u"], s["r"], s["jac"], s["loss"], s["lam"]
        active = s["active"] & ~done
        j_t = j_t * s["scale"][:, None, :]
        loss_t = jnp.where(ok_t & jnp.all(jnp.isfinite(j_t), axis=(1, 2)), 0.5 * jnp.sum(r_t**2, axis=1), jnp.inf)
        if kernel.damped:
            # The single fit's trust-region rule (`_fit.TRUST_REGION`), with the
            # damping as the inverse radius: a step achieving `low` of its predicted
            # reduction is taken, the damping /`widen` above `high`, x`shrink` when
            # rejected. (Nielsen's update, tried first, left 8 in 40 random Gemini
            # starts crawling at the iteration budget where this leaves 3.)
            predicted = loss - 0.5 * jnp.sum((r + jnp.einsum("bmp,bp->bm", jac, delta)) ** 2, axis=1)
            rho = (loss - loss_t) / jnp.where(predicted > 0, predicted, 1.0)
            accept = active & (loss_t < loss) & (rho > TRUST_REGION.low_cutoff)
            factor = jnp.where(accept, jnp.where(rho > TRUST_REGION.high_cutoff, 1 / TRUST_REGION.high_constant, 1.0),
                               1 / TRUST_REGION.low_constant)
            lam = jnp.where(active, lam * factor, lam)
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
            lam=lam, active=active & ~diverged & ~done, iterations=s["iterations"] + active,
            status=jnp.where(done, _CONVERGED, jnp.where(diverged, _DIVERGED, s["status"])),
        )

    def body(s):
        ranking = s["k"] < n_starts
        damped, gauss_newton, _ = _steps(s["jac"], s["r"], s["lam"] if kernel.damped else jnp.zeros(b))
        # What the Gauss-Newton correction would gain: k standard errors away from
        # the minimum, gain / loss ~ k^2 / (n - p).
        gain = s["loss"] - 0.5 * jnp.sum((s["r"] + jnp.einsum("bmp,bp->bm", s["jac"], gauss_newton)) ** 2, axis=1)
        done = ~ranking & s["active"] & small(gauss_newton, s)
        floor = gain <= FLOOR * kernel.integrator.rtol * s["loss"] + kernel.atol**2
        delta = jnp.where((s["active"] & ~done)[:, None], damped if kernel.damped else gauss_newton, 0.0)
        trial = jax.lax.dynamic_index_in_dim(candidates, jnp.minimum(s["k"], n_candidates - 1), axis=1, keepdims=False)
        point = jnp.where(ranking, trial, s["start"] + s["scale"] * (s["u"] + delta))
        r_t, j_t, ok_t = _evaluate(kernel, point, s["fixed"], slots, s["data"])
        return jax.lax.cond(ranking, lambda: candidate(s, trial, r_t, j_t, ok_t),
                            lambda: step(s, delta, done, floor, r_t, j_t, ok_t))

    final = jax.lax.while_loop(cond, body, state)
    good, scale = final["good"], final["scale"]
    return dict(
        theta=jnp.where(good[:, None], final["start"] + scale * final["u"], final["chosen"]),
        start=final["chosen"],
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
    mapped = jax.shard_map(block, mesh=mesh, in_specs=(replicated, spec, replicated, replicated, replicated),
                           out_specs=spec, check_vma=False)
    return jax.jit(mapped), NamedSharding(mesh, spec)


#: A chunk ends once no more than this fraction of its flights is still iterating;
#: those are resumed together afterwards (a few slow flights would otherwise keep
#: every flight of their chunk iterating: a vmapped loop runs to its slowest member).
RELEASE = 1 / 32


#: Candidate starts per member in the compiled solve: fewer are padded (by
#: repeating the last, never evaluated), so that one program serves every call.
STARTS = 4


def run_members(kernel: Kernel, members: Members, slots, *, max_iterations: int = 100, devices=None,
                release: float = 0.0) -> dict:
    """`solve_members` compiled (and sharded over `devices`), results as NumPy.

    ``members.start`` is ``(B, p)`` or ``(B, K, p)`` candidates per member (padded
    to `STARTS`). With shared steps the integrations of a block interact at the
    level of the integrator's tolerance (1e-6 relative by default), below the
    termination tolerance: results equal single fits to a few thousandths of a
    standard error.

    The member count must be a multiple of the device count; each device fits an
    equal block. In a multi-process run (``jax.process_count() > 1``) `members`
    are this process's members, all processes run one program sharded over the
    global devices and must call with the same shapes; results are this process's.
    """
    devices = tuple(devices or jax.devices())
    function, sharding = _compiled(kernel, devices)
    candidates = np.asarray(members.start)
    candidates = candidates if candidates.ndim == 3 else candidates[:, None, :]
    count = candidates.shape[1]
    width = -(-count // STARTS) * STARTS
    candidates = np.concatenate([candidates, np.repeat(candidates[:, -1:], width - count, axis=1)], axis=1)
    members = jax.tree.map(np.asarray, eqx.tree_at(lambda m: m.start, members, candidates))
    slots = tuple(np.asarray(s) for s in slots)
    scalars = (np.asarray(max_iterations), np.asarray(release), np.asarray(count))

    def call(members, slots, scalars):
        iterations, release, count = scalars
        return function(iterations, members, slots, release, count)

    if sharding is not None:  # several processes: one global program
        members = jax.tree.map(lambda a: jax.make_array_from_process_local_data(sharding, a), members)
        return {k: _local(v) for k, v in call(members, slots, scalars).items()}
    # One process: every device gets its block of members as its own call, made
    # from a thread of its own. XLA's CPU client runs a call on the thread that
    # makes it (two calls from one thread ran one after the other: no gain from two
    # devices), and releases Python's lock meanwhile, so the threads' calls run side
    # by side. (One shard_map program over several CPU host devices deadlocked here
    # from ~64 flights per device, jax 0.10.2: likely the batched-LAPACK deadlock
    # `_steps` describes; not tried again.)
    size = candidates.shape[0] // len(devices)
    if len(devices) == 1:
        parts = [call(members, slots, scalars)]
    else:
        placed = [jax.device_put((jax.tree.map(lambda a: a[i * size:(i + 1) * size], members), slots, scalars), d)
                  for i, d in enumerate(devices)]
        with ThreadPoolExecutor(len(devices)) as pool:
            parts = list(pool.map(lambda p: jax.block_until_ready(call(*p)), placed))
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}


def _local(array) -> np.ndarray:
    """This process's rows of a global array sharded along axis 0, in order."""
    if jax.process_count() == 1:
        return np.asarray(array)
    shards = sorted(array.addressable_shards, key=lambda s: s.index[0].start or 0)
    return np.concatenate([np.asarray(s.data) for s in shards])
