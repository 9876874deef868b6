"""`fit_batch`: chunks of flights through the compiled kernel, stragglers resumed,
failures rescued from the single-fit start, and the results gathered.

A failing flight never changes the results of the others beyond the integration
tolerance (shared step sequences make results depend on the company a flight keeps
at the level of the integrator's rtol/atol).
"""

from __future__ import annotations

import dataclasses
import time
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from .._data import as_flights
from .._errors import ParameterError
from .._simulate import Integrator
from .cores import one_blas_thread
from .kernel import Kernel
from .plan import _check_flights, _guess_table, _members, _plan, _stacked
from .result import BatchResult, _readonly, _statistics
from .solver import _CONVERGED, _MAX_ITERATIONS, RELEASE, STATUS, run_members
from .starts import _batched_starts, _single_candidates

#: Flights per chunk and device when `chunk_size` is not given. On a CPU the
#: cost per fit is lowest near 64 (B3 at N = 2,000: 107, 138, 150-166, 126-140, 88
#: and 38 fits/s at 16, 32, 64, 128, 256 and 512: smaller chunks pay per-step
#: overhead, larger ones share finer steps and wait longer for their slowest
#: flight); an accelerator wants thousands of flights in flight.
DEFAULT_CHUNK = {"cpu": 64}
DEFAULT_CHUNK_ACCELERATOR = 8192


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


@one_blas_thread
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
    - `chunk_size`: flights per compiled call and device (default 64 on a CPU,
      8192 on an accelerator); memory grows linearly with it.
    - `devices`: devices to shard each chunk over (default ``jax.devices()``: every
      CPU core once `use_cpu_cores` was called, every GPU).
    - `progress`: called on the host as ``progress(done, total)`` (flights) after
      every chunk.
    - `shared_steps`: share one step sequence among flights with identical
      stations (default: yes where they are identical); False integrates each
      flight with its own steps.
    - `rescue`: refit flights that did not converge from the single fit's
      data-based start (`Problem.starting_values` without the guess; slower per
      flight), as `fit` does with ``restart=True``; a refit replaces the first only
      if it converges. ``info["rescued"]`` counts them.

    **Returns:** a `BatchResult`. Flights that do not converge have NaN `values`
    and their status says why; they never alter the other flights' results.

    Raises `DataError`/`ParameterError` for unusable input (naming the flight).
    """
    from .. import models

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

    def prepare(rows, size, starts_of, shared):
        """The kernel and members fitting flights `rows` (padded to `size` members)
        from the candidate starts ``starts_of(padded)`` (``(size, p)`` or
        ``(size, K, p)``, ranked in the solve)."""
        padded = pad(rows, size)
        modes.append("shared-steps" if shared else "per-flight")
        return dataclasses.replace(kernel, shared_steps=shared), _members(plan, stacked, starts_of(padded), padded)

    def run(rows, size, starts_of, shared, budget=max_iterations, release=0.0):
        out = run_members(*prepare(rows, size, starts_of, shared), slots, max_iterations=budget, devices=devices,
                          release=release)
        return {k: v[: len(rows)] for k, v in out.items()}

    def single_starts(rows, guesses=guess_table):
        """The single fit's candidates per flight, ``(len(rows), K, p)`` (a flight
        with fewer repeats its last)."""
        cache: dict[int, np.ndarray] = {}
        for i in rows:
            if i not in cache:
                cache[i] = _single_candidates(plan, flights[i], plan.fixed_values[i], guesses[i])
        per_row = [cache[i] for i in rows]
        return np.stack([[c[min(k, len(c) - 1)] for k in range(max(map(len, per_row)))] for c in per_row])

    def batch_starts(rows):
        table = guess_table[rows]
        if np.all(np.isfinite(table)):
            return table
        starts = _batched_starts(plan, flights, rows, table)
        if starts is None:
            return single_starts(rows)
        vectorised[rows] = True
        return starts

    def gather(rows, fitting):
        nonlocal done
        for key, value in fitting.result().items():
            outputs.setdefault(key, np.zeros((n,) + value.shape[1:], value.dtype))[rows] = value[: len(rows)]
        done += len(rows)
        if progress is not None and len(rows):
            progress(done, n)

    # The chunks, fitted by a thread of their own: the host computes the next
    # chunk's starting values while the devices fit the current one.
    release = RELEASE if jax.process_count() == 1 else 0.0
    with ThreadPoolExecutor(1) as runner:
        pending = None
        for (rows, size), shared in zip(pieces, sharing):
            prepared = prepare(rows, size, batch_starts, shared)
            if pending is not None:
                gather(*pending)
            pending = rows, runner.submit(run_members, *prepared, slots, max_iterations=max_iterations,
                                          devices=devices, release=release)
        if pending is not None:
            gather(*pending)

    # The few slow flights released by their chunks, resumed together from their best
    # iterate (same groups, so shared steps where they were shared).
    released = np.flatnonzero(outputs["start_ok"] & (outputs["status"] == _MAX_ITERATIONS)
                              & (outputs["iterations"] < max_iterations))
    for rows in _chunks(released[np.argsort([groups[i] for i in released], kind="stable")], groups, size):
        budget = int(max_iterations - outputs["iterations"][rows].min())
        out = run(rows, size, lambda padded: outputs["theta"][padded], shared_of(pad(rows, size)), budget=budget)
        used = outputs["iterations"][rows]
        for key, value in out.items():
            if key != "start":  # the flight's start stays the one it started from
                outputs[key][rows] = value
        outputs["iterations"][rows] = np.minimum(used + out["iterations"], max_iterations)

    rescued = 0
    # Worth a rescue: a vectorised start (the single fit's heuristics go further) or a
    # guess (the data-based start may do better); a flight that started from the
    # single fit's own start already failed from it.
    guessed = np.any(np.isfinite(guess_table), axis=1)
    retry = np.flatnonzero((outputs["status"] != _CONVERGED) & (vectorised | guessed)) if rescue else np.zeros(0, int)
    if jax.process_count() > 1:  # a rescue round would need every process to agree on it
        retry = retry[:0]
    unguessed = np.full_like(guess_table, np.nan)
    for rows in _chunks(retry[np.argsort([groups[i] for i in retry], kind="stable")], groups, size):
        out = run(rows, size, lambda padded: single_starts(padded, unguessed), shared_of(pad(rows, size)))
        better = out["status"] == _CONVERGED
        for key, value in out.items():
            outputs[key][rows[better]] = value[better]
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
        start=_readonly(outputs["start"]),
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
