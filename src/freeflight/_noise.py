"""The noise model of a fit: how every residual is weighted, and what is estimated.

Every fit minimises the sum of squares of *weighted* residuals
``(measured - fitted) / sigma``, sigma the noise of the measured value:

- ``"common"``: one sigma for every channel, estimated by the fit (every weight 1:
  the paper's unweighted sum of squares; the default when every channel has the
  same unit, as the angles of a range do). The fit's ``sd`` is that sigma, in the
  channels' unit.
- ``"per-channel"``: one sigma per channel, estimated jointly with the unknowns by
  maximum likelihood (output error): the relaxation of Maine & Iliff (1985) and
  Jategaonkar (2015, sec. 4.11): fit at fixed weights, set ``sigma_j^2`` to the mean
  square of channel j's residuals, refit, until no sigma changes by more than
  `policy.RELAX_TOLERANCE` (relative). Its fixed point is the maximum of the
  likelihood with the noise covariance diagonal and unknown. The default when the
  channels' units differ or are not given (flight-test outputs in m/s, rad, rad/s,
  m/s^2). The first fit weighs every channel alike when the channels share one
  unit, else by the spread of its measured values (a unit, not a noise). Per-channel
  sigmas also absorb model error confined to one channel (a bias in beta raises
  beta's sigma and lowers its weight), which is why the angles of a range default
  to one common sigma.
- ``{channel: sigma}``: known sigmas in the channels' units, and per-station sigmas
  from columns ``sigma_<channel>`` of the data (used wherever they are given: a
  station's column value beats the mapping's). The fit reports the chi-square
  ``sum (r / sigma)^2`` and the reduced chi-square under those names, and its
  standard errors are *not* rescaled by the fit (lmfit's ``scale_covar=False``).

With estimated noise (common, per-channel) the covariance is scaled by
``s^2 = chi2 / (n - p)`` of the weighted residuals (for per-channel noise ~``n / (n -
p)``, the degrees-of-freedom correction of the maximum-likelihood sigmas).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping

import numpy as np

from . import _policy as policy
from ._errors import DataError, FreeflightWarning, ParameterError
from ._model import channel_unit

#: The noise models by name; a mapping of sigmas is the third kind, ``"known"``.
KINDS = ("common", "per-channel")
#: Prefix of the columns holding per-station sigmas.
SIGMA_PREFIX = "sigma_"


@dataclasses.dataclass(frozen=True)
class Noise:
    """A resolved noise model (`resolve` builds one).

    - `kind`: ``"common"``, ``"per-channel"`` or ``"known"``.
    - `sigma`: ``{channel: sigma}`` the weights are ``1 / sigma`` of (channel units);
      for a known channel given by columns only, NaN.
    - `columns`: channels whose per-station sigmas come from ``sigma_<channel>``.
    - `relax`: re-estimate the per-channel sigmas from the fit (False: the weights
      are given, e.g. a diagnosis refitting at its base fit's noise).
    """

    kind: str
    sigma: Mapping[str, float]
    columns: tuple[str, ...] = ()
    relax: bool = False

    @property
    def estimated(self) -> bool:
        """Whether the fit estimates the noise level (its covariance is rescaled by it)."""
        return self.kind != "known"

    def fixed(self, sigma: Mapping[str, float]) -> "Noise":
        """This noise model at the given sigmas, no longer relaxed."""
        return dataclasses.replace(self, sigma=dict(sigma), relax=False)

    def weights(self, model, flights, shape) -> np.ndarray:
        """``1 / sigma`` of every value ``(F, S, C)`` (stations padded as
        `stack_flights` pads them: 1.0 past a flight's last station)."""
        weight = np.ones(shape)
        for c, channel in enumerate(model.channel_names):
            for f, flight in enumerate(flights):
                sigma = np.full(flight.n_stations, float(self.sigma.get(channel, 1.0)))
                if channel in self.columns:
                    given = np.asarray(flight.columns[SIGMA_PREFIX + channel], dtype=float)
                    sigma = np.where(np.isfinite(given), given, sigma)
                weight[f, : flight.n_stations, c] = 1.0 / sigma
        return weight


def channel_units(model) -> dict[str, str]:
    """``{channel: unit}`` (`freeflight._model.channel_unit`; "" where the model says
    nothing)."""
    return {c: channel_unit(model, c) for c in model.channel_names}


def _sigma_value(value, where: str) -> float:
    try:
        sigma = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}: sigma {value!r} is not a number") from None
    if not (math.isfinite(sigma) and sigma > 0):
        raise ParameterError(f"{where}: sigma {sigma!r} must be positive and finite")
    return sigma


def resolve(noise, model, flights, n_free: int) -> Noise:
    """The `Noise` of a fit of `model` to `flights` with `n_free` unknowns, from the
    user's `noise` (None, a name of `KINDS`, ``{channel: sigma}``, or a `Noise`).

    None: known where the data carry ``sigma_<channel>`` columns for every channel,
    else ``"common"`` for one channel and when every channel has the same known unit
    (the angles of a range, all in degrees: the paper's weighting), ``"per-channel"``
    when their units differ or are not given.
    Raises `ParameterError` for an unknown name or an unusable sigma, `DataError` for a
    ``sigma_`` column of a channel the model lacks, a column sigma that is not
    positive where its channel is measured, a channel without any sigma, or a channel
    with no more measured values than unknowns under ``"per-channel"``.
    """
    if isinstance(noise, Noise):
        return noise
    channels = model.channel_names
    columns = _sigma_columns(model, flights)
    if noise is None:
        shared = len(channels) == 1 or _one_unit(model)
        noise = {} if columns and set(columns) == set(channels) else "common" if shared else "per-channel"
    if isinstance(noise, str):
        if noise not in KINDS:
            raise ParameterError(f"unknown noise model {noise!r}; use one of {', '.join(KINDS)} or "
                                 "{channel: sigma}")
        if columns:
            warnings.warn(f"noise={noise!r} estimates the noise: the columns "
                          f"{', '.join(SIGMA_PREFIX + c for c in columns)} are not used", FreeflightWarning,
                          stacklevel=4)
        if noise == "per-channel":
            check_per_channel(model, flights, n_free)
            return Noise("per-channel", _first_sigmas(model, flights), relax=True)
        return Noise("common", dict.fromkeys(channels, 1.0))
    if not isinstance(noise, Mapping):
        raise TypeError(f"noise must be None, one of {', '.join(KINDS)} or a mapping {{channel: sigma}}, "
                        f"not {type(noise).__name__}")
    sigma = {}
    for channel, value in noise.items():
        if channel not in channels:
            raise ParameterError(f"noise: {channel!r} is not a channel of model {model.name!r} "
                                 f"(channels: {', '.join(channels)})")
        sigma[channel] = _sigma_value(value, f"noise[{channel!r}]")
    for channel in channels:
        if channel in columns:
            _check_column(model, flights, channel, fallback=channel in sigma)
            sigma.setdefault(channel, math.nan)
        elif channel not in sigma:
            raise DataError(f"noise: channel {channel!r} has no sigma: give noise[{channel!r}] or a column "
                            f"{SIGMA_PREFIX}{channel}")
    return Noise("known", sigma, columns)


def _sigma_columns(model, flights) -> tuple[str, ...]:
    """The channels with a ``sigma_`` column in some flight; `DataError` for a
    ``sigma_`` column naming no channel of the model."""
    found = dict.fromkeys(name[len(SIGMA_PREFIX):] for flight in flights for name in flight.columns
                          if name.startswith(SIGMA_PREFIX))
    for channel in found:
        if channel not in model.channel_names:
            raise DataError(f"column {SIGMA_PREFIX}{channel}: {channel!r} is not a channel of model "
                            f"{model.name!r} (channels: {', '.join(model.channel_names)})")
    return tuple(found)


def _check_column(model, flights, channel: str, fallback: bool) -> None:
    """Every station where `channel` is measured has a usable sigma (its column's,
    or the mapping's where the column is empty and `fallback`)."""
    column = SIGMA_PREFIX + channel
    for flight in flights:
        measured = np.isfinite(np.asarray(flight.columns[channel], dtype=float))
        given = np.asarray(flight.columns.get(column, np.full(flight.n_stations, np.nan)), dtype=float)
        with np.errstate(invalid="ignore"):
            bad = measured & ((np.isfinite(given) & ~(given > 0)) | (~np.isfinite(given) & (not fallback)))
        if bad.any():
            i = int(np.argmax(bad))
            value = "empty" if not np.isfinite(given[i]) else repr(float(given[i]))
            raise DataError(f"flight {flight.name!r}, row {i + 1} of the flight (x = {float(flight.x[i])!r}), column "
                            f"{column!r}: {value}; a sigma must be positive where {channel!r} is measured")


def _one_unit(model) -> bool:
    """Whether every channel of `model` has the same known unit."""
    units = set(channel_units(model).values())
    return len(units) == 1 and "" not in units


def check_per_channel(model, flights, n_free: int) -> None:
    """`DataError` unless every channel has more measured values over `flights` than
    the `n_free` unknowns (``"per-channel"`` estimates its sigma from them; `fit_batch`
    checks each flight)."""
    for channel in model.channel_names:
        count = sum(int(np.count_nonzero(np.isfinite(np.asarray(f.columns[channel], dtype=float))))
                    for f in flights if channel in f.columns)
        if count <= n_free:
            raise DataError(f"noise='per-channel': channel {channel!r} has {count} measured values for {n_free} "
                            "unknowns, too few to estimate its sigma; use noise='common' or give its sigma")


def _first_sigmas(model, flights) -> dict[str, float]:
    """The sigmas of the first fit of a per-channel relaxation: alike when the
    channels share one known unit (the unweighted fit), else each channel's spread
    (standard deviation of its measured values over every flight; 1 where it has
    none)."""
    if _one_unit(model):
        return dict.fromkeys(model.channel_names, 1.0)
    sigma = {}
    for channel in model.channel_names:
        values = np.concatenate([np.asarray(f.columns[channel], dtype=float) for f in flights])
        values = values[np.isfinite(values)]
        spread = float(np.std(values)) if values.size > 1 else 0.0
        sigma[channel] = spread if spread > 0 and math.isfinite(spread) else 1.0
    return sigma


def estimate(residuals, mask, measured, channels) -> dict[str, float]:
    """The maximum-likelihood sigma of every channel: the root mean square of its
    residuals ``(F, S, C)`` (channel units) where `mask` ``(F, S, C)`` is set, at
    least `policy.SIGMA_FLOOR` of the largest `measured` magnitude (exact data)."""
    residuals, mask = np.asarray(residuals, dtype=float), np.asarray(mask) > 0
    measured = np.abs(np.asarray(measured, dtype=float))
    out = {}
    for c, channel in enumerate(channels):
        r = residuals[..., c][mask[..., c]]
        floor = policy.SIGMA_FLOOR * max(float(np.max(measured[..., c][mask[..., c]], initial=0.0)), 1.0)
        out[channel] = max(float(np.sqrt(np.mean(r**2))), floor) if r.size else math.nan
    return out


def settled(old: Mapping[str, float], new: Mapping[str, float]) -> bool:
    """Whether a relaxation has settled: no sigma changed by more than
    `policy.RELAX_TOLERANCE` of itself."""
    return all(abs(new[c] - old[c]) <= policy.RELAX_TOLERANCE * max(abs(old[c]), 1e-300) for c in new)


def scatter(x, values, window: int = 7, degree: int = 3) -> float:
    """A model-free estimate of the noise of one flight's channel: the root mean
    square, over every run of `window` consecutive measured stations, of the
    residuals of a least-squares polynomial of `degree` in x (each window's sum of
    squares divided by its ``window - degree - 1`` degrees of freedom). The part of
    the signal a cubic does not follow over seven stations adds to it, so it is an
    upper bound of the noise (close to it where the stations resolve the motion,
    several times it on sparse range data). NaN with fewer than `window` stations."""
    x, values = np.asarray(x, dtype=float), np.asarray(values, dtype=float)
    keep = np.isfinite(values) & np.isfinite(x)
    return float(scatter_rows(x[keep], values[keep][None], window, degree)[0])


def scatter_rows(x, rows, window: int = 7, degree: int = 3) -> np.ndarray:
    """`scatter` of rows ``(B, S)`` of flights measured at the same stations `x`
    ``(S,)``, every value finite: ``(B,)``. The windows' polynomial bases depend on
    `x` alone, so they are factored once for all rows."""
    x, rows = np.asarray(x, dtype=float), np.asarray(rows, dtype=float)
    if x.size < window:
        return np.full(len(rows), math.nan)
    runs = np.lib.stride_tricks.sliding_window_view(np.arange(x.size), window)
    t = x[runs] - x[runs].mean(axis=1, keepdims=True)
    t = t / np.maximum(np.ptp(t, axis=1, keepdims=True), 1e-300)
    q, _ = np.linalg.qr(t[..., None] ** np.arange(degree + 1))  # (windows, window, degree + 1)
    y = rows[:, runs]  # (B, windows, window)
    r = y - np.einsum("wsk,wtk,bwt->bws", q, q, y)
    return np.sqrt(np.mean(np.sum(r**2, axis=2) / (window - degree - 1), axis=1))
