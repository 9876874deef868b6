"""`BatchResult`: the outcome of `fit_batch`, one independent fit per flight, as arrays.

Conventions for flights that fail: ``converged`` is False, ``status`` says why
(``"max-iterations"``, ``"diverged"``, ``"start-failed"``), and their `values` and
`stderr` are NaN; the best iterate reached stays available in `best`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from collections.abc import Mapping

import numpy as np

from .._errors import ParameterError
from .._model import Model
from .._io import provenance
from .._text import number

#: What each status (`solver.STATUS`) means for the user.
_MESSAGES = {
    "converged": "converged: corrections and residual changes below tolerance",
    "max-iterations": "stopped at the iteration budget; values are NaN, best iterate in `best`",
    "diverged": "the corrections diverged; values are NaN",
    "non-finite": "non-finite values during the solve; values are NaN",
    "stalled": "no trial step was accepted for many steps in a row; values are NaN, last iterate in `best`",
    "integration-failed": "the final point did not integrate; values are NaN",
    "start-failed": "the starting values do not integrate; give a better guess for this flight",
    "refused": "not fitted: a value beyond the magnitude limit (see info['refused'])",
    "failed": "the solver failed; values are NaN",
}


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
      (sqrt of the diagonal of ``sd^2 (J^T J)^-1``, widened for autocorrelated
      residuals; `stderr_white` the white-noise value, `freeflight._statistics`); NaN
      for a flight that did not converge, and stderr NaN for a combination its data
      cannot determine.
    - `noise` ``(N, C)``: every flight's sigma of each channel (`noise_model`
      ``"common"``, ``"per-channel"`` or ``"known"``, as in `fit`).
    - `best` ``(N, p)``: the best iterate of every flight (the start for
      ``"start-failed"``), for diagnosis and restarts.
    - `start` ``(N, p)``: the starting values used.
    - `covariance` ``(N, p, p)``: NaN where not converged.
    - `converged` ``(N,)`` bool, `status` (``"converged"``, ``"max-iterations"``,
      ``"diverged"``, ``"start-failed"``, ...), `iterations` ``(N,)`` (accepted
      corrections), `steps` ``(N,)`` (solver steps, rejected ones included),
      `sd` ``(N,)`` (sqrt(SSR / (n - p)) at the best iterate, of the weighted
      residuals: deg for common noise, normalised otherwise), `n_observations`.
    - `fixed`: ``{base: (N,) values}`` of the fixed parameters.
    - `info`: how the batch ran: seconds, ``chunks`` (calls of the compiled
      program, one per window of a queue), ``chunk_size`` (slots per device),
      devices, ``modes`` (step sharing per queue), rescues.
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
    steps: np.ndarray | None = None
    stderr_white: np.ndarray | None = None
    stderr_dof: np.ndarray | None = None  # (N, p) degrees of freedom of each stderr^2 (Parameter.stderr_dof)
    noise: np.ndarray | None = None
    noise_model: str = "common"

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
            lines.append(f"- time: {seconds:.2f} s ({number(n / seconds, 3)} fits/s)")
        ok = self.converged
        if ok.any():
            lines.append(f"- iterations: median {np.median(self.iterations[ok]):.0f}, max {self.iterations[ok].max()}")
            label = "sd" if self.noise_model == "common" else "normalised sd"
            lines.append(f"- {label}: median {np.median(self.sd[ok]):.4g}, max {np.max(self.sd[ok]):.4g}")
            if self.noise is not None and self.noise_model != "common":
                lines.append(f"- noise ({self.noise_model}), median sigma: " + ", ".join(
                    f"{c} {number(float(np.median(self.noise[ok, k])))}" for k, c in enumerate(self.model.channel_names)))
            lines += ["", "| parameter | mean | std over flights | median | median stderr |", "|---|---|---|---|---|"]
            for j, base in enumerate(self.free):
                v, e = self.values[ok, j], self.stderr[ok, j]
                lines.append(f"| {base} | {np.mean(v):.6g} | {np.std(v):.3g} | {np.median(v):.6g} | "
                             f"{number(np.nanmedian(e) if np.isfinite(e).any() else None, 3)} |")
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
                "noise": ({c: clean(float(v)) for c, v in zip(self.model.channel_names, self.noise[i])}
                          if self.noise is not None else None),
                "best": {b: clean(float(v)) for b, v in zip(self.free, self.best[i])},
                "fixed": {b: float(v[i]) for b, v in self.fixed.items()},
            })
        info = {k: v for k, v in self.info.items() if isinstance(v, (int, float, str, bool, list, tuple))}
        return {"model": self.model.name, "free": list(self.free), "noise_model": self.noise_model,
                "n_flights": len(self),
                "n_converged": self.n_converged, "info": info, "flights": flights, "provenance": provenance()}

    def _repr_markdown_(self) -> str:  # Jupyter shows the summary, not the record
        return self.summary()

    def __repr__(self) -> str:
        return f"BatchResult({self.model.name!r}, {len(self)} flights, {self.n_converged} converged)"

    def to_json(self, path=None, *, indent: int = 2, overwrite: bool = False) -> str:
        """`to_dict` as strict JSON text (`freeflight._io.dumps`: non-finite numbers are
        null and listed under ``"non_finite"``); also written atomically to `path` when
        given. An existing file is replaced only with ``overwrite=True``; so the data file
        survives."""
        from .._io import to_json

        return to_json(self.to_dict(), path, indent=indent, overwrite=overwrite)
