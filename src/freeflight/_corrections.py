"""The differential corrections of every fit: optimistix steps driven over a queue
of members in fixed slots.

`fit` is one member, `fit_batch` many (one per flight), a diagnosis round one per
candidate extension; all run here. The program holds `Corrections.slots` slots.
Each pass of its loop makes one optimistix ``step`` (`policy.solver`) in every slot,
vmapped over the slots, so every pass integrates once per slot, at one evaluation
site. A slot works through its member in two phases:

1. *rank*: each start candidate of the member is evaluated (a step from a fresh
   solver state at the candidate: optimistix's first step evaluates its point), and
   the one with the smallest sum of squares is kept, its Jacobian scaling the
   unknowns (`policy.column_scale`);
2. *solve*: optimistix steps from the chosen start until its termination test
   (`policy.RTOL`, `policy.ATOL`) or the noise floor (`policy.NOISE_FLOOR`) says it
   has converged, it fails, stalls (`policy.STALLED`) or spends its budget.

optimistix hands back, with each step, the objective's ``aux`` (residuals and
Jacobian) at the step's *input*, the last accepted point; that point, within the
termination tolerance of the step just accepted after it, is the member's solution,
so no evaluation is spent after the last step.

A slot whose member is done takes the next member of the queue at once, so the cost
of a batch follows its median member, not its slowest (a vmapped loop would run
until the last member finished). A member that fails does so alone, with its status.

Members arrive in windows of `Corrections.window` through one compiled program; the
slots and their members in progress are carried from one window to the next, and the
last window drains them. The iteration history is part of each slot's state.
Everything read from optimistix is its public interface: ``init``, ``step``,
``terminate`` and the objective's own ``aux``. optimistix and equinox are imported
by the functions that trace the programs, not by this module: a process that loads
its programs stored (a warm ``freeflight fit``) never imports them, nor diffrax and
lineax (issue #21; `tests/test_compiled.py` checks it).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from . import _policy as policy
from ._blocks import Blocks, column_norms, gain as block_gain
from ._evaluate import Evaluation, Member, local_values, output_shapes
from ._compiled import Program

if TYPE_CHECKING:
    import optimistix as optx

#: Phases of a slot.
RANK, SOLVE, IDLE = range(3)

#: Statuses of a member, indexed by their codes in `Outcome.status`.
STATUS = ("converged", "max-iterations", "diverged", "non-finite", "stalled", "start-failed", "failed")
(CONVERGED, MAX_ITERATIONS, DIVERGED, NON_FINITE, STALLED, START_FAILED, FAILED) = range(len(STATUS))


@dataclasses.dataclass(frozen=True)
class Corrections:
    """A compiled differential-corrections program (static: a new one compiles anew).

    - `evaluation`: the model, its integration and how members are evaluated.
    - `solver`: a solver name of `policy.SOLVERS` (not ``"auto"``), or an optimistix
      least-squares solver (e.g. one with other tolerances, for a study).
    - `slots`: members solved side by side (1: no `vmap` at all).
    - `window`: members handed to one call of the program.
    - `max_steps`: optimistix steps per member (candidate evaluations not counted).
    - `record`: keep every accepted iterate's unknowns (``history_y``), for the
      iteration log; the losses are always kept.
    - `blocks`: the block-arrow structure of a one-member joint fit
      (`freeflight._blocks`): its Jacobian stays in flight blocks
      (`Evaluation.local`, set here) and its linear solves and noise floor go by blocks.
    """

    evaluation: Evaluation
    solver: str | optx.AbstractLeastSquaresSolver = "levenberg-marquardt"
    slots: int = 1
    window: int = 1
    max_steps: int = policy.MAX_ITERATIONS
    record: bool = False
    blocks: Blocks | None = None

    def __post_init__(self):
        if self.blocks is not None and not self.evaluation.local:
            object.__setattr__(self, "evaluation", dataclasses.replace(self.evaluation, local=True))

    @property
    def history(self) -> int:
        """Entries of a member's history: the start, every accepted correction, the end."""
        return self.max_steps + 2

    @functools.cached_property
    def optimistix(self) -> optx.AbstractLeastSquaresSolver:
        return policy.solver(self.solver, self.blocks) if isinstance(self.solver, str) else self.solver



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Slot:
    """The state of one slot (a leading axis over slots in the loop)."""

    ident: jax.Array  # () the member's id (the caller's), -1 when idle
    row: jax.Array  # () the member's output row in this call
    phase: jax.Array  # () RANK, SOLVE or IDLE
    member: Member
    k: jax.Array  # () next candidate to evaluate
    best_loss: jax.Array  # () smallest loss among the candidates evaluated
    start: jax.Array  # (p,) the chosen start (while ranking: the best candidate so far)
    scale: jax.Array  # (p,) its column scale
    y: jax.Array  # (p,) scaled unknowns: theta = start + scale * y
    solver: object  # the dynamic part of optimistix's state
    steps: jax.Array  # () optimistix steps taken
    rejected: jax.Array  # () consecutive rejected steps
    count: jax.Array  # () entries of the history
    history_loss: jax.Array  # (T,) 0.5 * sum of squares of every accepted iterate
    history_y: jax.Array  # (T, p) or (T, 0): their scaled unknowns


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Outcome:
    """What the corrections give back per member (leading axis: output rows).

    ``theta``: the solution, the last accepted point (the first candidate when the
    start failed); ``start`` and ``scale``: the chosen start and the scaling (theta =
    start + scale * y); ``status`` (`STATUS` codes), ``steps`` (optimistix steps,
    the last one's trial included), ``count`` (history entries: the start and every
    accepted iterate, the solution last);
    ``residuals`` ``(m,)`` and ``jacobian`` ``(m, p)`` (with respect to theta) at
    the solution; ``history_loss`` ``(T,)`` and ``history_y`` ``(T, p)``.
    """

    ident: jax.Array
    theta: jax.Array
    start: jax.Array
    scale: jax.Array
    status: jax.Array
    steps: jax.Array
    count: jax.Array
    residuals: jax.Array
    jacobian: jax.Array
    history_loss: jax.Array
    history_y: jax.Array


def solution_finite(outcome: Outcome) -> bool:
    """Whether one member's `outcome` row (NumPy) has finite unknowns, residuals and
    Jacobian at its solution."""
    return all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in (outcome.theta, outcome.residuals,
                                                                         outcome.jacobian))


def outcome_status(outcome: Outcome) -> str:
    """The status of one member's `outcome` row (NumPy), as every result says it
    (`fit`, `fit_batch`, `profile`, `diagnose`): its `STATUS`, but
    ``"integration-failed"`` where its solution is not finite (`solution_finite`),
    whatever the solver's status (a start that failed stays ``"start-failed"``)."""
    status = STATUS[int(outcome.status)]
    return status if status == "start-failed" or solution_finite(outcome) else "integration-failed"


def converged(outcome: Outcome) -> bool:
    """Whether one member's `outcome` row (NumPy) converged (`outcome_status`)."""
    return outcome_status(outcome) == "converged"


def trimmed(outcome: Outcome, shape) -> Outcome:
    """One member's `outcome` (no leading axis) of a problem padded to more
    stations (`Problem.padded`), its residual and Jacobian rows cut back to the
    stations of `shape` ``(F, S, C)``."""
    f, s, c = shape
    residuals = np.asarray(outcome.residuals).reshape(f, -1, c)
    if residuals.shape[1] == s:
        return outcome
    jacobian = np.asarray(outcome.jacobian)
    cut = jacobian.reshape(f, -1, c, jacobian.shape[-1])[:, :s]
    return dataclasses.replace(outcome, residuals=residuals[:, :s].reshape(-1),
                               jacobian=cut.reshape((f, s * c, -1) if jacobian.ndim == 3 else (f * s * c, -1)))


def _column_scale(corrections: Corrections, jacobian):
    """`policy.column_scale` of a dense Jacobian or one in flight blocks."""
    if corrections.blocks is None:
        return policy.column_scale(jacobian)
    return policy.scale_of_norms(column_norms(corrections.blocks, jacobian))


def _where(condition, new, old):
    """`jnp.where` on every array of two pytrees of the same structure."""
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), new, old)


def _fresh(corrections: Corrections, member: Member):
    """optimistix's initial state (dynamic part, static part) for one member at u = 0.

    A Gauss-Newton solver's state is made from `ShapedObjective`, which traces no
    integration (any other solver's from the objective itself)."""
    import equinox as eqx  # where the program is traced: see the module docstring
    import optimistix as optx

    from ._objective import Frame, Objective, ShapedObjective

    (p,), dtype = member.candidates.shape[-1:], member.candidates.dtype
    shapes = output_shapes(corrections.evaluation, member.data.mask.shape, p)
    f_struct = jax.ShapeDtypeStruct(shapes[0], dtype)
    aux_struct = (f_struct, jax.ShapeDtypeStruct(shapes[1], dtype))
    objective = (ShapedObjective(corrections.evaluation, shapes)
                 if isinstance(corrections.optimistix, optx.AbstractGaussNewton) else Objective(corrections.evaluation))
    frame = Frame(jnp.zeros(p, dtype), jnp.ones(p, dtype), member)
    state = corrections.optimistix.init(objective, jnp.zeros(p, dtype), frame, {}, f_struct, aux_struct, frozenset())
    return eqx.partition(state, eqx.is_array)


@policy.per_member
def _floor_gain(residuals, jacobian):
    """``(||P r||^2, rank)``: what the full Gauss-Newton correction would gain (P the
    projection onto the Jacobian's columns), and how many columns the Jacobian has.

    By the normal equations and a Cholesky factor (``gain = g^T (J^T J)^-1 g``, g =
    J^T r): the test compares the gain with 1e-6 of the sum of squares, so the
    squared condition number (up to ~1e8 for the scaled unknowns of these fits)
    costs nothing that matters, and it is the cheapest of the ways tried (Householder
    QR, Gram-Schmidt). One Cholesky per member (`policy.per_member`). A zero column (an inert padding
    unknown) adds nothing; a tiny ridge keeps an undetermined combination from
    breaking the factor.
    """
    gram, projected = jacobian.T @ jacobian, jacobian.T @ residuals
    diagonal = jnp.diagonal(gram)
    used = diagonal > 0
    gram = gram + jnp.diag(jnp.where(used, 1e-12 * diagonal, 1.0))
    factor = jnp.linalg.cholesky(gram)
    half = jax.scipy.linalg.solve_triangular(factor, projected, lower=True)
    return jnp.sum(half**2), jnp.sum(used)


def _status_of(result) -> jax.Array:
    """Our status code for a failed optimistix result."""
    import optimistix as optx

    return jnp.select([result == optx.RESULTS.nonlinear_divergence, result == optx.RESULTS.nonfinite],
                      [DIVERGED, NON_FINITE], FAILED)


def _advance(corrections: Corrections, static_state, fresh_state, slot: Slot):
    """One pass for one slot: a step, then what its phase makes of it. Returns the
    slot, its output record and whether its member finished (the record is that
    member's outcome then)."""
    import equinox as eqx
    import optimistix as optx

    from ._objective import Frame, Objective

    objective, solver = Objective(corrections.evaluation, batched=corrections.slots > 1), corrections.optimistix
    member = slot.member
    rank, solve = slot.phase == RANK, slot.phase == SOLVE
    candidate = member.candidates[jnp.minimum(slot.k, member.candidates.shape[0] - 1)]
    frame = Frame(jnp.where(rank, candidate, slot.start), jnp.where(rank, 1.0, slot.scale), member)
    y_in = jnp.where(solve, slot.y, 0.0)
    state_in = eqx.combine(_where(solve, slot.solver, fresh_state), static_state)
    y_out, state_out, (residuals, jacobian) = solver.step(objective, y_in, frame, {}, state_in, frozenset())
    terminate, result = solver.terminate(objective, y_out, frame, {}, state_out, frozenset())
    loss = 0.5 * jnp.sum(residuals**2)
    finite = jnp.isfinite(loss) & jnp.all(jnp.isfinite(jacobian))
    loss = jnp.where(finite, loss, jnp.inf)

    # rank: keep the best candidate; after the last, start solving from it (or fail).
    better = rank & (loss < slot.best_loss)
    k = slot.k + rank
    ranked = rank & (k >= member.count)
    best_loss = jnp.where(better, loss, slot.best_loss)
    start_failed = ranked & ~jnp.isfinite(best_loss)
    begin = ranked & ~start_failed
    start = jnp.where(better, candidate, slot.start)
    scale = jnp.where(better, _column_scale(corrections, jacobian), slot.scale)

    # solve: the input is a new iterate when the previous step moved; the history
    # takes each once.
    keep = solve & (slot.rejected == 0)
    history_loss = jnp.where(keep, slot.history_loss.at[slot.count].set(loss), slot.history_loss)
    history_y = slot.history_y
    if corrections.record:
        history_y = jnp.where(keep, history_y.at[slot.count].set(y_in), history_y)
    count = slot.count + keep
    steps = slot.steps + solve
    y_finite = jnp.all(jnp.isfinite(y_out))
    moved = jnp.any(y_out != y_in) & y_finite
    rejected = jnp.where(moved, 0, slot.rejected + 1)
    gain, used = (_floor_gain(residuals, jacobian) if corrections.blocks is None
                  else block_gain(corrections.blocks, residuals, jacobian))
    floored = finite & (gain <= policy.NOISE_FLOOR * jnp.min(member.data.tolerance[..., 0]) * 2 * loss)
    stalled = rejected >= policy.STALLED
    # At a stall the input is the last accepted point: how many standard errors away
    # is the minimum still?
    dof = jnp.maximum(jnp.sum(member.data.mask) - used, 1)
    resolved = finite & (gain * dof <= policy.RESOLUTION**2 * 2 * loss)
    ok = result == optx.RESULTS.successful
    converged = (terminate & ok) | floored | (stalled & resolved)
    failed = ~ok | ~y_finite
    done = solve & (converged | failed | stalled | (steps >= corrections.max_steps))
    failure = jnp.where(ok, NON_FINITE, _status_of(result))  # a failed solver, or y itself non-finite
    status = jnp.select([start_failed, converged, failed, stalled], [START_FAILED, CONVERGED, failure, STALLED],
                        MAX_ITERATIONS)

    finished = done | start_failed
    record = Outcome(
        ident=slot.ident,
        theta=jnp.where(solve, slot.start + slot.scale * y_in, member.candidates[0]),
        start=jnp.where(solve, slot.start, member.candidates[0]),
        scale=slot.scale,
        status=status,
        steps=steps,
        count=count,
        residuals=residuals,
        jacobian=jacobian / (local_values(frame.scale, member, 1.0)[:, None, :] if corrections.blocks is not None
                             else frame.scale),
        history_loss=history_loss,
        history_y=history_y,
    )
    phase = jnp.select([begin, finished], [SOLVE, IDLE], slot.phase)
    slot = Slot(
        ident=slot.ident, row=slot.row, phase=phase, member=member, k=k, best_loss=best_loss,
        start=jnp.where(rank, start, slot.start), scale=jnp.where(rank, scale, slot.scale),
        y=jnp.where(solve & y_finite, y_out, jnp.where(begin, 0.0, slot.y)),
        solver=_where(begin, fresh_state, eqx.partition(state_out, eqx.is_array)[0]),
        steps=jnp.where(solve, steps, 0), rejected=jnp.where(solve, rejected, 0), count=jnp.where(solve, count, 0),
        history_loss=history_loss, history_y=history_y,
    )
    return slot, record, finished


def _empty_slots(corrections: Corrections, window: Member, fresh_state) -> Slot:
    """Idle slots holding copies of the window's first member (never evaluated for
    a result: an idle slot's outputs are dropped)."""
    b, t = corrections.slots, corrections.history
    p = window.candidates.shape[-1]
    dtype = window.candidates.dtype
    member = jax.tree.map(lambda a: jnp.broadcast_to(a[0], (b,) + a.shape[1:]), window)
    width = p if corrections.record else 0
    return Slot(
        ident=jnp.full(b, -1, int), row=jnp.full(b, -1, int), phase=jnp.full(b, IDLE, int), member=member, k=jnp.zeros(b, int),
        best_loss=jnp.full(b, jnp.inf, dtype), start=jnp.zeros((b, p), dtype), scale=jnp.ones((b, p), dtype),
        y=jnp.zeros((b, p), dtype), solver=jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), fresh_state),
        steps=jnp.zeros(b, int), rejected=jnp.zeros(b, int), count=jnp.zeros(b, int),
        history_loss=jnp.full((b, t), jnp.inf, dtype), history_y=jnp.zeros((b, t, width), dtype),
    )


def _pack(record: Outcome) -> jax.Array:
    """Every leaf of the slots' records side by side, ``(slots, width)`` float64: one
    scatter per pass writes the finished ones (eleven scatters, one per leaf, were a
    quarter of the program's instructions and of its compilation time)."""
    b = record.ident.shape[0]
    return jnp.concatenate([leaf.reshape(b, -1).astype(record.theta.dtype) for leaf in jax.tree.leaves(record)],
                           axis=1)


def _unpack(packed: np.ndarray, like: Outcome) -> Outcome:
    """`_pack`'s inverse on the host: rows of ``packed`` as an `Outcome` shaped like
    the ``jax.ShapeDtypeStruct`` tree `like` (without its leading axis)."""
    leaves, treedef = jax.tree.flatten(like)
    out, begin = [], 0
    for leaf in leaves:
        size = int(np.prod(leaf.shape[1:], dtype=int))
        part = packed[:, begin: begin + size].reshape((len(packed),) + leaf.shape[1:])
        out.append(part.astype(leaf.dtype) if np.issubdtype(leaf.dtype, np.integer) else part)
        begin += size
    return jax.tree.unflatten(treedef, out)


def _idle_slots(corrections: Corrections, window: Member) -> Slot:
    return _empty_slots(corrections, window, _fresh(corrections, jax.tree.map(lambda a: a[0], window))[0])


def _run_window(corrections: Corrections, slots: Slot, window: Member, idents, n_window, drain):
    """One call: load the window's `n_window` members into the slots as they free,
    carrying members already in the slots (their rows are ``window + slot``); with
    `drain`, run until every slot is idle. Returns ``(slots, packed outcome rows)``
    (`_pack`; ident -1 in a row that no member finished in)."""
    b, w = corrections.slots, corrections.window
    dynamic_fresh, static_state = _fresh(corrections, jax.tree.map(lambda a: a[0], window))
    active = slots.phase != IDLE
    slots = dataclasses.replace(slots, row=jnp.where(active, w + jnp.arange(b), -1))
    # vmapped even for one slot: the evaluation's `custom_vmap` rule integrates a single
    # flight without vmap anyway, and the unbatched program (real `lax.cond`s in
    # optimistix's step instead of selects) gave run-to-run differences at the
    # integration-noise level under load (alternating inputs; cause not found), the
    # vmapped one none.
    step = jax.vmap(functools.partial(_advance, corrections, static_state, dynamic_fresh))
    like = _record_structure(corrections, window)  # the layout `_pack` writes and `_unpack` reads
    width = sum(int(np.prod(leaf.shape[1:], dtype=int)) for leaf in jax.tree.leaves(like))
    outcome = jnp.concatenate([jnp.full((w + b, 1), -1.0), jnp.zeros((w + b, width - 1))], axis=1)  # ident -1

    def load(carry):
        slots, outcome, taken = carry
        idle = slots.phase == IDLE
        index = taken + jnp.cumsum(idle) - 1
        loads = idle & (index < n_window)
        index = jnp.clip(index, 0, w - 1)
        incoming = jax.tree.map(lambda a: a[index], window)
        fresh = dataclasses.replace(
            slots, ident=idents[index], row=index, phase=jnp.full(b, RANK), member=incoming, k=jnp.zeros(b, int),
            best_loss=jnp.full(b, jnp.inf, slots.best_loss.dtype), start=incoming.candidates[:, 0],
            scale=jnp.ones_like(slots.scale), y=jnp.zeros_like(slots.y), steps=jnp.zeros(b, int),
            rejected=jnp.zeros(b, int), count=jnp.zeros(b, int),
            history_loss=jnp.full_like(slots.history_loss, jnp.inf), history_y=jnp.zeros_like(slots.history_y),
        )
        slots = jax.tree.map(lambda new, old: jnp.where(loads.reshape((-1,) + (1,) * (old.ndim - 1)), new, old),
                             fresh, slots)
        return slots, taken + jnp.sum(loads)

    def body(carry):
        slots, outcome, taken = carry
        slots, taken = load((slots, outcome, taken))
        slots, record, finished = step(slots)
        rows = jnp.where(finished, slots.row, w + b)  # out of range: dropped
        return slots, outcome.at[rows].set(_pack(record), mode="drop"), taken

    def cond(carry):
        slots, _, taken = carry
        return (taken < n_window) | (drain & jnp.any(slots.phase != IDLE))

    slots, outcome, _ = jax.lax.while_loop(cond, body, (slots, outcome, jnp.asarray(0)))
    return slots, outcome


class _Program:
    """The compiled programs of one `Corrections` (one per shapes of its members,
    kept across processes: `freeflight._exported`): the idle slots a queue starts
    from, and one window of the queue. Slots travel between calls as the flat list
    of their arrays."""

    def __init__(self, corrections: Corrections):
        self.corrections = corrections
        self._idle = Program("idle-slots", functools.partial(_idle_slots, corrections), corrections)
        self._window = Program("window", self._run_flat, corrections)
        self._starts: dict = {}
        self._idle_slots: dict = {}  # (shapes, device) -> idle slots, for one slot

    def _run_flat(self, slot_leaves, window, idents, n_window, drain):
        structure = self._idle.output_structure(window)
        slots = jax.tree.unflatten(structure, slot_leaves)
        slots, outcome = _run_window(self.corrections, slots, window, idents, n_window, drain)
        return jax.tree.leaves(slots), outcome

    def start(self, window: Member, device=None):
        """``(idle slots, outcome row structure)`` for windows shaped like `window`
        (built once per shapes: the slots' contents are placeholders). The idle slot
        of a one-slot program is kept and reused (its call costs a tenth of a fit's
        corrections; the programs do not consume their inputs)."""
        key = tuple((np.shape(a), np.asarray(a).dtype.str) for a in jax.tree.leaves(window))
        if key not in self._starts:
            self._starts[key] = _record_structure(self.corrections, window)
        idle = self._idle_slots.get((key, device))
        if idle is None:
            idle = self._idle(window, device=device)
            if self.corrections.slots == 1:
                self._idle_slots[key, device] = idle
        return idle, self._starts[key]

    def window(self, slots: list, window: Member, idents, n_window, drain, device=None):
        """One call of the queue (`_run_window`): ``(slots, packed outcome rows)``."""
        out = self._window(slots, window, idents, n_window, drain, device=device)
        return out[:-1], out[-1]


def _record_structure(corrections: Corrections, window: Member) -> Outcome:
    """The shapes of an `Outcome` row (with a leading axis of 1), as `_advance` makes it."""
    p = window.candidates.shape[-1]
    (m,), jacobian = output_shapes(corrections.evaluation, window.data.mask.shape[1:], p)
    t = corrections.history

    def like(*shape, dtype=float):
        return jax.ShapeDtypeStruct((1,) + shape, np.dtype(dtype))

    return Outcome(ident=like(dtype=int), theta=like(p), start=like(p), scale=like(p), status=like(dtype=int),
                   steps=like(dtype=int), count=like(dtype=int), residuals=like(m), jacobian=like(*jacobian),
                   history_loss=like(t), history_y=like(t, p if corrections.record else 0))


@functools.lru_cache(maxsize=None)
def _compiled(corrections: Corrections) -> _Program:
    return _Program(corrections)


def stack(members: Sequence[Member]) -> Member:
    """Members of one shape stacked along a new leading axis (NumPy)."""
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(leaf) for leaf in leaves]), *members)


def run(corrections: Corrections, ids: Sequence[int], build: Callable[[list], Member], *,
        devices: Sequence | None = None, follow_up: Callable | None = None,
        progress: Callable[[int, int], None] | None = None, calls: list | None = None) -> dict:
    """Solve the members `ids` through the compiled `corrections`.

    **Arguments:**

    - `ids`: the members to solve (ints, unique), in queue order.
    - `build(ids) -> Member`: the members of those ids stacked along a leading axis
      (NumPy; host side). Called one window at a time, the next window's while the
      device solves the current one.
    - `devices`: the members are split evenly over them (default: JAX's default
      device); each device runs its own queue from a thread of its own (XLA's CPU
      client runs a call on its caller's thread and releases Python's lock
      meanwhile, so several devices work side by side).
    - `follow_up(ids, outcome) -> new ids or None`: called on the host after each
      window with the ids and `Outcome` rows (NumPy) of the members finished in it;
      new ids (unique; `build` must know them) join the end of that device's queue.
    - `progress(done, total)`: members finished and queued so far, after each window.
    - `calls`: if given, one entry (the device) is appended per call of the program.

    **Returns:** ``{id: Outcome row (NumPy)}`` for every member solved.
    """
    ids = [int(i) for i in ids]
    devices = tuple(devices) if devices else (None,)
    parts = [part for part in (ids[i::len(devices)] for i in range(len(devices))) if part]
    results: dict[int, Outcome] = {}
    lock = threading.Lock()
    counts = {"done": 0, "total": len(ids)}
    program = _compiled(corrections)
    w = corrections.window

    def window_of(queue):
        members = jax.tree.map(lambda a: _pad_rows(a, w), build(list(queue)))
        return members, np.array(list(queue) + [-1] * (w - len(queue)))

    def one_device(device, queue):
        position, slots, builder, upcoming = 0, None, None, None
        try:
            while True:
                take = queue[position: position + w]
                members, idents = upcoming.result() if upcoming is not None else window_of(take)
                if list(idents[: len(take)]) != take:  # the queue changed under the prefetch
                    members, idents = window_of(take)
                position += len(take)
                drain = position >= len(queue)
                if not drain:  # build the next window while this one is solved
                    builder = builder or ThreadPoolExecutor(1)
                    upcoming = builder.submit(window_of, queue[position: position + w])
                if device is not None:
                    members, idents = jax.device_put((members, idents), device)
                if slots is None:
                    slots, like = program.start(members, device)
                slots, packed = program.window(slots, members, idents, np.asarray(len(take)), np.asarray(drain), device)
                packed = np.asarray(packed)
                finished = np.flatnonzero(packed[:, 0] >= 0)  # the ident column
                outcome = _unpack(packed[finished], like)
                rows = {int(i): jax.tree.map(lambda a, r=r: a[r], outcome) for r, i in enumerate(outcome.ident)}
                added = follow_up(list(rows), outcome) if (follow_up is not None and rows) else None
                added = [int(i) for i in added or ()]
                with lock:
                    if calls is not None:
                        calls.append(device)
                    results.update(rows)
                    counts["done"] += len(rows)
                    counts["total"] += len(added)
                    if progress is not None:
                        progress(counts["done"], counts["total"])
                if added:
                    queue = queue + added
                    upcoming = None
                elif drain:
                    return
        finally:
            if builder is not None:
                builder.shutdown(wait=True)

    if len(parts) == 1:
        one_device(devices[0], parts[0])
    elif parts:
        with ThreadPoolExecutor(len(parts)) as pool:
            list(pool.map(lambda pair: one_device(*pair), zip(devices, parts)))
    return results


def _pad_rows(a, w):
    """`a` with its rows repeated (the last) up to `w` (an empty window: zeros)."""
    a = np.asarray(a)
    return a if len(a) == w else np.concatenate([a, np.repeat(a[-1:], w - len(a), axis=0)])
