"""The numerical policy of every fit: one place for each decision.

`fit`, `fit_batch` and `diagnose` all run the differential corrections of
`freeflight._corrections` with what this module says: the optimistix solver of
each name and the order ``"auto"`` tries them in, when the corrections end, how
the unknowns are scaled, how many start candidates a member may bring, and when
the data do not determine a combination of unknowns. Change a number here and
every caller follows.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

#: Termination of the corrections (optimistix's Cauchy criterion, max norm), on the
#: scaled unknowns and on the residuals. A unit change of a scaled unknown moves the
#: residuals by about one unit of the channels (root sum of squares), so 1e-5 stops
#: when the corrections are a few millionths of a typical standard error (measured:
#: coefficients within 4e-7 relative of a 1e-8 fit, in a third of the iterations).
RTOL = 1e-5
ATOL = 1e-5

#: The corrections also end (converged) once the full Gauss-Newton correction from
#: the current point would lower the sum of squares by less than ``NOISE_FLOOR *
#: rtol`` of it (`rtol`: the integrator's): the integration's own noise in the sum
#: of squares, where a trial step's outcome is noise. Such a correction is worth
#: under ``sqrt(NOISE_FLOOR * rtol * (n - p))`` standard errors (0.004 for one
#: 24-station flight, 0.009 for the four Gemini flights at rtol 1e-6). Without it,
#: the fit of one B1 flight spent 15 of its 29 steps rejecting noise. (Measured: 0.1
#: stops single fits a step earlier or later; members integrated with shared steps,
#: whose company changes their step sequence, carry ~1e-6 relative noise and
#: stalled in 4 of 256 fits at 0.1, none at 1.)
NOISE_FLOOR = 1.0

#: A member whose last `STALLED` trial steps were all rejected has stopped making
#: progress (Levenberg-Marquardt's trust region shrunk by 4^10, or a line search
#: halved ten times): integration noise hides the way on. It has converged to the
#: resolution of its integration if the Gauss-Newton correction still to come is
#: worth at most `RESOLUTION` standard errors (``sqrt(gain / sd^2)``); else it ends
#: as ``"stalled"``. Measured on 128 shared-step flights: the two that stalled were
#: 0.005 and 0.007 standard errors from their single fits' minima.
STALLED = 10
RESOLUTION = 0.01

#: Two fits of one problem from different starts (a user's guess, the data-based
#: start) reached the same minimum when no free unknown differs by more than this
#: many standard errors; then the guess is kept. Distinct minima lie tens apart
#: (Gemini-like data from a poor guess: C3 28 standard errors off); one minimum
#: reached twice differs by integration noise (exact tricyclic data: ~1).
SAME_MINIMUM = 3.0


def better_minimum(a_values, a_stderr, a_ssr: float, a_sd: float, b_values, b_ssr: float, b_sd: float) -> bool:
    """Whether converged fit a is a better minimum than converged fit b of the same
    problem (free values, a's standard errors, sums of squares, sds): some unknown
    lies more than `SAME_MINIMUM` of a's standard errors away (NaN, undetermined:
    never), and a's sum of squares is smaller by more than the integration resolves
    (``RESOLUTION^2 sd^2``). Else they tie: one minimum reached from two starts."""
    with np.errstate(invalid="ignore"):
        apart = np.abs(np.asarray(a_values) - np.asarray(b_values)) > SAME_MINIMUM * np.asarray(a_stderr)
    return bool(np.any(apart)) and b_ssr - a_ssr > RESOLUTION**2 * min(a_sd, b_sd) ** 2

#: The per-channel relaxation (`freeflight._noise`) has settled once no channel's sigma
#: changes by more than this fraction of itself between two fits: its effect on the
#: unknowns is then ~1e-4 of their standard errors. A relaxation that has not settled
#: after `MAX_RELAXATIONS` fits says so in the result's warnings. A channel's sigma
#: is never taken below `SIGMA_FLOOR` of its largest measured magnitude (exact data:
#: the residuals are integration error).
RELAX_TOLERANCE = 1e-4
MAX_RELAXATIONS = 20
SIGMA_FLOOR = 1e-12

#: The integration is accurate enough when refitting at tolerances `TIGHTER` times
#: smaller moves no fitted channel by more than `INTEGRATION_SHARE` of its sigma
#: (`fit` checks every fit at the solution; with the default integrator it tightens
#: and refits, at most `TIGHTENINGS` times, never below `FINEST_TOLERANCE`).
INTEGRATION_SHARE = 0.01
TIGHTER = 100.0
TIGHTENINGS = 2
FINEST_TOLERANCE = 1e-12


def integration_move(fine, coarse, mask, sigma) -> tuple[float, int]:
    """How far a refit at finer tolerances moved the fitted channels: the largest
    change between `fine` and `coarse` ``(..., C)`` (residuals or fitted values in the
    channels' units) where measured (`mask` > 0), in units of its channel's sigma
    ``(C,)``, and that channel's index. A change where the sigma is 0, or one that is
    not finite, counts as infinite. The integration passes while the move is at most
    `INTEGRATION_SHARE`."""
    fine, coarse = np.asarray(fine, dtype=float), np.asarray(coarse, dtype=float)
    change = np.where(np.asarray(mask) > 0, np.abs(fine - coarse), 0.0).reshape(-1, fine.shape[-1])
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = np.where(change > 0, change / np.asarray(sigma, dtype=float), 0.0)
    relative = np.where(np.isnan(change) | np.isnan(relative), np.inf, relative)
    if relative.size == 0:
        return 0.0, 0
    worst = np.unravel_index(int(np.argmax(relative)), relative.shape)
    return float(relative[worst]), int(worst[1])


#: A converged fit is still called poor (a warning says so, `freeflight._fit`) where
#: its residuals are more than `POOR_FIT` times what comparable fits reach: the
#: scatter of the data about local cubics (`freeflight._noise.scatter`, an upper
#: bound of the noise), the other flights of the same fit, or the stated sigmas.
#: Residuals below `EXACT_SHARE` of a channel's largest measured magnitude are exact
#: data's integration error and never poor.
POOR_FIT = 4.0
EXACT_SHARE = 1e-4

#: With stated sigmas, a converged fit is also poor where its residuals are at least
#: `STATED_SHARE` times the sigmas (root reduced chi-square) and a chi-square test
#: rejects the sigmas at `STATED_P`, its degrees of freedom divided by the
#: residuals' variance inflation (`freeflight._statistics.variance_inflation` of
#: each channel's residual model, the largest), so that autocorrelated noise at the
#: stated level does not pass for misfit. Measured on a six-dof programme of three
#: shots (known sigmas): at a wrong alias of the fast arm (25 stations over 150 m;
#: Cma off by 148%, the spin of the wrong sign) the residuals are 1.49 times the
#: sigmas, p = 1e-32; the right fits (50 over 150 m, 25 over 200 m) 1.00, p ~ 0.5.
STATED_SHARE = 1.25
STATED_P = 1e-3

#: Solver steps a fit may take by default (candidate evaluations not counted).
MAX_ITERATIONS = 100

#: Limits on sizes that would exhaust memory, checked before any work (`check_limit`):
#: the solver keeps ~100 bytes of history per step, and `synthesize` ~100 bytes per
#: station. Raise one with its environment variable (``FREEFLIGHT_MAX_ITERATIONS``,
#: ``FREEFLIGHT_MAX_STATIONS``: stations of all flights of one `synthesize` call).
LIMITS = {"max_iterations": 100_000, "max_stations": 10_000_000}


def check_iterations(max_iterations) -> None:
    """Raise `ParameterError` unless `max_iterations` is a positive integer within
    ``LIMITS["max_iterations"]`` (`fit`, `fit_batch` and the CLI check it here)."""
    from ._errors import ParameterError

    if not isinstance(max_iterations, (int, np.integer)) or isinstance(max_iterations, bool) or max_iterations < 1:
        raise ParameterError(f"max_iterations must be a positive integer, not {max_iterations!r}")
    check_limit("max_iterations", int(max_iterations), "max_iterations")


def check_limit(name: str, value: int, what: str) -> None:
    """Raise `ParameterError` if `value` exceeds the limit `name` (of `LIMITS`, or its
    environment variable); `what` says which argument gave it."""
    import os

    from ._errors import ParameterError

    variable = f"FREEFLIGHT_{name.upper()}"
    try:
        limit = int(os.environ.get(variable, LIMITS[name]))
    except ValueError:
        raise ParameterError(f"{variable}={os.environ[variable]!r} is not an integer") from None
    if value > limit:
        raise ParameterError(f"{what} = {value:,} is above the limit of {limit:,} {name.split('_')[1]} "
                             f"(it would exhaust memory); set {variable} to raise it")


#: Start candidates per member in one compiled solve: a member with fewer has the
#: rest padded (never evaluated), so that one program serves every call.
CANDIDATES = 4


def station_bucket(n: int) -> int:
    """The stations a single fit's compiled solve holds for flights of up to `n`
    stations: the next of 8, 12, 16, 24, 32, 48, ... (powers of two and 1.5 times
    them), so that files of similar length share one program (kept across processes:
    `freeflight._compiled`) at most a third more stations' work (the padded ones
    repeat the last station and weigh nothing)."""
    bucket = 8
    while bucket < n:
        bucket = bucket * 3 // 2 if bucket & (bucket - 1) == 0 else bucket * 4 // 3
    return bucket

#: Singular values of the column-normalised Jacobian below this fraction of the
#: largest mark a combination of unknowns the data cannot determine.
RANK_TOLERANCE = 1e-9


def per_member(function: Callable) -> Callable:
    """`function` (of arrays) whose batched form under `vmap` calls it once per
    member (`lax.map`) instead of once on the batch.

    For the linear algebra inside the corrections: jaxlib's batched LAPACK kernels
    (QR, Cholesky, SVD) split the batch over XLA's CPU thread pool and block a pool
    thread until the parts are done; two devices doing so at once (`fit_batch` on
    two cores, a thread per device) hold both threads of a two-core pool and wait
    for each other for ever (seen: B4 on two cores, ``jax::ParallelBatchMap`` in
    ``lapack_dgeqrf_ffi`` on both pool threads)."""
    wrapped = jax.custom_batching.custom_vmap(function)

    @wrapped.def_vmap
    def _each(axis_size, in_batched, *args):
        args = [a if batched else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)) for a, batched in zip(args, in_batched)]
        if axis_size == 1:  # a single fit: no loop
            out = jax.tree.map(lambda a: a[None], wrapped(*(a[0] for a in args)))
        else:
            out = jax.lax.map(lambda member: wrapped(*member), tuple(args))
        return out, jax.tree.map(lambda _: True, out)

    return wrapped


#: What ``solver="auto"`` runs: Levenberg-Marquardt (Gauss-Newton corrections inside
#: a trust region, so that a trial point whose integration fails or that raises the
#: sum of squares is a rejected step, never a result), then, for a member it did not
#: bring to convergence, damped Gauss-Newton from the same start. Measured (B1, case
#: 1): from starts 20-30% off the damped Gauss-Newton alone sometimes settles in a
#: wrong minimum where Levenberg-Marquardt reaches the right one.
AUTO = ("levenberg-marquardt", "damped-gauss-newton")

#: Every solver name a fit accepts.
SOLVERS = ("auto", "levenberg-marquardt", "damped-gauss-newton", "gauss-newton")


def solver(name: str, blocks=None):
    """The optimistix solver called `name` (one of `SOLVERS` but ``"auto"``), with
    this module's tolerances and trust region; ``"gauss-newton"`` is the paper's
    plain, undamped correction. Built by `freeflight._solvers` (imported here, when
    a program is traced: a process that loads its programs stored never imports
    optimistix).

    `blocks` (`freeflight._blocks.Blocks`): the linear solves go by the block-arrow
    structure of a joint fit (`_solvers.Schur`) instead of the dense SVD (`_solvers.MinimumNorm`)."""
    from . import _solvers

    return _solvers.build(name, blocks)


def attempts(name) -> tuple:
    """The solvers a fit with ``solver=name`` tries, in order (an optimistix solver
    instance: itself, its scalar fields as floats)."""
    if not isinstance(name, str):
        from ._solvers import concrete

        return (concrete(name),)
    return AUTO if name == "auto" else (name,)


#: Levenberg-Marquardt's trust region (`freeflight._solvers.TrustRegion`, optimistix's
#: `ClassicalTrustRegion` with these fields): widened tenfold after a step whose actual
#: reduction is at least 3/4 of the predicted one (optimistix's default: 3.5x above
#: 0.99), shrunk fourfold below 1/100, and also accepting a step whose actual and
#: predicted changes of the sum of squares are both below `NEGLIGIBLE_STEP` of it
#: (MINPACK's ``ftol`` test).
#:
#: Measured on the Gemini problem: from the data-based start 10 iterations instead
#: of 21; from 40 random starts 20% off, the same 36 reach the minimum, in a median
#: 11 iterations instead of 15. At the minimum the next correction is ~1e-11 and its
#: actual change pure rounding (~1e-14 relative), which fails the ratio test half
#: the time (14 rejected steps in a row were seen); accepted, its negligible step
#: meets the termination test at once. A step this small is worth under ~1e-4
#: standard errors.
TRUST_REGION = {"high_cutoff": 0.75, "high_constant": 10.0}
NEGLIGIBLE_STEP = 1e-10


def column_scale(jacobian):
    """``1 / ||column||`` of a Jacobian ``(..., m, p)``: the change of each unknown
    that moves the residuals by one unit (1 where a column is zero or not finite).
    The corrections work on unknowns scaled by it, so that a coefficient of 1e-5
    and an angle of 10 degrees are treated alike."""
    return scale_of_norms(jnp.linalg.norm(jacobian, axis=-2))


def scale_of_norms(norms):
    """`column_scale` from the column norms (of a Jacobian in flight blocks, say)."""
    usable = jnp.isfinite(norms) & (norms > 0)
    return jnp.where(usable, 1.0 / jnp.where(usable, norms, 1.0), 1.0)
