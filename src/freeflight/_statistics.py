"""The statistics of a fit, computed once for single and batch results alike.

Conventions, stated once (every function takes arrays with any leading batch axes):

- residual = measured - fitted; ``ssr`` its sum of squares over the n measured
  values; ``dof = n - p`` with p free unknowns (at least 1);
- ``sd = sqrt(ssr / dof)``: the estimate of the measurement noise, the paper's
  "standard deviation of the fit";
- covariance ``sd^2 (J^T J)^-1`` from the SVD of the column-normalised Jacobian J of
  the residuals at the solution; singular values below `policy.RANK_TOLERANCE` of
  the largest mark combinations of unknowns the data cannot determine: every
  unknown taking part in one (|component| > 0.1) is *undetermined* and has no
  standard error (NaN);
- ``aic = n log(ssr / n) + 2 p``, ``bic = n log(ssr / n) + p log n`` (Gaussian
  errors of unknown variance); ``-inf`` for a zero sum of squares (exact data).

The residuals are the fit's weighted ones (``(measured - fitted) / sigma``,
`freeflight._noise`); with known sigmas (``scaled=False``) the covariance is
``(J^T J)^-1``, not rescaled by ``sd^2``.

**Colored residuals.** Neighbouring stations' residuals are often correlated (model
error, turbulence, tracking filters); the white-noise covariance then understates
the uncertainty (AR(1) noise of lag-1 correlation 0.9 at 120 stations: 2.3x). Given
the residuals' layout (flights, stations, channels), each channel's residuals are
described by an autoregressive model along the stations (lag = one station, pooled
over the flights; Yule-Walker by Levinson-Durbin, order 0..`MAX_AR_ORDER` chosen by
BIC), and the covariance becomes the sandwich

    C = (J^T J)^-1  [sum over flights and channels of  J_fc^T R_c J_fc]  (J^T J)^-1

with ``R_c`` the residual covariance of channel c between stations (the AR model's
autocorrelation times the channel's variance ``gamma_c(0) n / (n - p)``; 1 for known
sigmas): the correction of Morelli & Klein (1997; SIDPAC's ``m_colores``) with the
residual autocorrelation from a fitted AR model instead of the raw sample one (which
the fit itself biases at the motion's own frequencies). Where every channel's order
is 0 (white residuals), ``stderr`` is the white-noise value; ``stderr_white`` always
is.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._policy import RANK_TOLERANCE

#: A component of a null-space vector above this names an unknown taking part in
#: an undetermined combination.
INVOLVED = 0.1
#: Highest order of the residuals' autoregressive model, and the autocorrelation
#: below which its lags are left out of the sandwich.
MAX_AR_ORDER = 10
NEGLIGIBLE_CORRELATION = 1e-6


@dataclasses.dataclass(frozen=True)
class Statistics:
    """Goodness of fit and uncertainty of one fit or a batch (leading axes alike).

    ``ssr``, ``n_observations``, ``dof``, ``sd``; ``covariance`` ``(..., p, p)``;
    ``stderr`` ``(..., p)`` (NaN where undetermined); ``determined`` ``(..., p)``;
    ``null_space`` ``(..., p, p)`` rows of right singular vectors with ``null``
    ``(..., p)`` marking those of undetermined combinations; with the residuals'
    layout given, ``stderr_white`` ``(..., p)`` (``stderr`` of white residuals),
    ``ar_order`` and ``lag1`` ``(..., C)`` (the residual model of each channel).
    """

    ssr: np.ndarray
    n_observations: np.ndarray
    dof: np.ndarray
    sd: np.ndarray
    covariance: np.ndarray
    stderr: np.ndarray
    determined: np.ndarray
    null_space: np.ndarray
    null: np.ndarray
    stderr_white: np.ndarray | None = None  # (..., p) white-noise standard errors
    ar_order: np.ndarray | None = None  # (..., C) order of each channel's residual model
    lag1: np.ndarray | None = None  # (..., C) lag-1 autocorrelation of each channel's residuals

    @property
    def n_free(self) -> int:
        return self.covariance.shape[-1]

    @property
    def aic(self) -> np.ndarray:
        return information_criteria(self.ssr, self.n_observations, self.n_free)[0]

    @property
    def bic(self) -> np.ndarray:
        return information_criteria(self.ssr, self.n_observations, self.n_free)[1]


def information_criteria(ssr, n, p):
    """``(aic, bic)`` of fits with sums of squares `ssr` over `n` values and `p`
    unknowns; ``-inf`` where ``ssr`` is 0."""
    ssr, n = np.asarray(ssr, dtype=float), np.asarray(n, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        fit = np.where(ssr > 0, n * np.log(np.where(ssr > 0, ssr, 1.0) / n), -np.inf)
    return fit + 2 * p, fit + p * np.log(n)


def statistics(residuals, jacobian, n_observations, *, scaled: bool = True, layout=None) -> Statistics:
    """The `Statistics` of fits with `residuals` ``(..., m)`` (0 where not measured)
    and their Jacobian ``(..., m, p)`` with respect to the free unknowns.

    `scaled`: the covariance is rescaled by ``sd^2`` (estimated noise); False for
    known sigmas. `layout`: ``(F, S, C)``, the residual vector's flights, stations
    and channels (``m = F S C``), for the covariance of colored residuals (see the
    module docstring); None treats the residuals as white."""
    residuals = np.asarray(residuals, dtype=float)
    jacobian = np.asarray(jacobian, dtype=float)
    n_observations = np.asarray(n_observations)
    p = jacobian.shape[-1]
    ssr = np.sum(residuals**2, axis=-1)
    dof = np.maximum(n_observations - p, 1)
    sd = np.sqrt(ssr / dof)
    if p == 0:
        empty = np.zeros(ssr.shape + (0, 0))
        return Statistics(ssr, n_observations, dof, sd, empty, empty[..., 0], empty[..., 0].astype(bool), empty,
                          empty[..., 0].astype(bool))
    with np.errstate(all="ignore"):
        # A non-finite derivative determines nothing (0); a column whose sum of
        # squares overflows is normalised by its largest entry first. Both keep
        # numbers LAPACK can take (inf or NaN in its input prints to stderr and fails).
        jacobian = np.where(np.isfinite(jacobian), jacobian, 0.0)
        norms = np.linalg.norm(jacobian, axis=-2, keepdims=True)
        if not np.all(np.isfinite(norms)):
            peak = np.max(np.abs(jacobian), axis=-2, keepdims=True)
            peak = np.where(peak > 0, peak, 1.0)
            norms = np.where(np.isfinite(norms), norms, peak * np.linalg.norm(jacobian / peak, axis=-2, keepdims=True))
        norms = np.where(np.isfinite(norms) & (norms > 0), norms, 1.0)
        u, singular, vt = np.linalg.svd(jacobian / norms, full_matrices=False)
        keep = singular > RANK_TOLERANCE * singular[..., :1]
        inverse = np.einsum("...kp,...k,...kq->...pq", vt, np.where(keep, 1.0 / np.where(keep, singular, 1.0) ** 2, 0.0),
                            vt)
        scale = norms[..., 0, :]
        variance = sd**2 if scaled else np.ones_like(sd)
        covariance = variance[..., None, None] * inverse / (scale[..., :, None] * scale[..., None, :])
        undetermined = np.einsum("...k,...kp->...p", ~keep, np.abs(vt) > INVOLVED) > 0

        def errors(cov):
            return np.where(undetermined, np.nan, np.sqrt(np.clip(np.diagonal(cov, axis1=-2, axis2=-1), 0, None)))

        white = errors(covariance)
        order = lag1 = None
        if layout is not None:
            shape = residuals.shape[:-1] + tuple(layout)
            r = residuals.reshape(shape)
            mask = (r != 0) | np.any(jacobian != 0, axis=-1).reshape(shape)
            basis = (u * keep[..., None, :]).reshape(shape + (u.shape[-1],))  # the columns' span, orthonormal
            order, lag1 = residual_orders(r, mask)
            if np.any(order > 0):
                autocovariance = residual_autocovariance(r, mask, basis, order)
                if not scaled:  # known sigmas: only the correlation is estimated
                    autocovariance = autocovariance / np.maximum(autocovariance[..., :1, :], 1e-300)
                middle = toeplitz_gram((jacobian / norms).reshape(shape + (p,)), autocovariance)
                colored = np.einsum("...pq,...qr,...rs->...ps", inverse, middle, inverse)
                colored = colored / (scale[..., :, None] * scale[..., None, :])
                chosen = np.any(order > 0, axis=-1)[..., None, None]
                covariance = np.where(chosen, colored, covariance)
        stderr = errors(covariance)
    return Statistics(ssr, n_observations, dof, sd, covariance, stderr, ~undetermined, vt, ~keep, white, order, lag1)




# -- colored residuals ----------------------------------------------------------------------
# Arrays are laid out (..., F, S, C): flights, stations, channels; lags count stations.


def _pair_sums(a, b, k, stations_axis):
    """``sum over flights and stations s of a[s] * b[s + k]``: `stations_axis` is the
    stations' (negative) axis, the flights' the one before it."""
    n = a.shape[stations_axis]
    head = np.take(a, np.arange(n - k), axis=stations_axis)
    tail = np.take(b, np.arange(k, n), axis=stations_axis)
    return np.sum(head * tail, axis=(stations_axis - 1, stations_axis))


def residual_orders(r, mask):
    """``(order, lag1)`` ``(..., C)``: each channel's autoregressive order by BIC
    (0..`MAX_AR_ORDER`, Yule-Walker on the sample autocovariances pooled over the
    flights) and its lag-1 sample autocorrelation."""
    top = int(min(MAX_AR_ORDER, max(r.shape[-2] - 2, 0)))
    count = np.maximum(np.sum(mask, axis=(-3, -2)), 1).astype(float)
    gamma = np.stack([_pair_sums(r, r, k, -2) for k in range(top + 1)], axis=-2) / count[..., None, :]
    _, innovation = _levinson(gamma, top)
    bic = count[..., None, :] * np.log(np.maximum(innovation, 1e-300)) + np.arange(top + 1)[:, None] * np.log(count)[
        ..., None, :]
    order = np.where(gamma[..., 0, :] > 0, np.argmin(bic, axis=-2), 0)
    lag1 = gamma[..., 1, :] / np.where(gamma[..., 0, :] > 0, gamma[..., 0, :], 1.0) if top >= 1 else 0 * count
    return order, lag1


def _levinson(gamma, top):
    """Levinson-Durbin on autocovariances ``(..., top + 1, C)``: the coefficients
    ``phi (..., order, lag, C)`` (lag 1..order in ``phi[..., order, 1:order + 1]``) and
    relative innovation variances ``(..., order, C)`` of every order 0..top."""
    rho = gamma / np.where(gamma[..., :1, :] > 0, gamma[..., :1, :], 1.0)
    phi = np.zeros(rho.shape[:-2] + (top + 1, top + 1) + rho.shape[-1:])
    innovation = np.ones(rho.shape[:-2] + (top + 1,) + rho.shape[-1:])
    for k in range(1, top + 1):
        previous = phi[..., k - 1, 1:k, :]
        reflection = (rho[..., k, :] - np.sum(previous * rho[..., k - 1:0:-1, :], axis=-2)) / np.maximum(
            innovation[..., k - 1, :], 1e-300)
        reflection = np.clip(reflection, -0.9999, 0.9999)  # a stationary model
        phi[..., k, 1:k, :] = previous - reflection[..., None, :] * previous[..., ::-1, :]
        phi[..., k, k, :] = reflection
        innovation[..., k, :] = innovation[..., k - 1, :] * (1 - reflection**2)
    return phi, innovation


def _ar_autocovariance(gamma, order, n_stations):
    """The autocovariance at lags 0..L ``(..., L + 1, C)`` of the AR model of each
    channel's `order` fitted to ``gamma`` (lags 0..top): ``gamma`` up to the order, the
    model's recursion beyond, until it falls below `NEGLIGIBLE_CORRELATION`."""
    top = gamma.shape[-2] - 1
    phi, _ = _levinson(gamma, top)
    chosen = np.take_along_axis(phi, order[..., None, None, :], axis=-3)[..., 0, 1:, :]  # (..., top, C)
    rho = gamma / np.where(gamma[..., :1, :] > 0, gamma[..., :1, :], 1.0)
    sequence = [np.ones(order.shape)]
    for k in range(1, n_stations):
        value = sum(chosen[..., i - 1, :] * sequence[k - i] for i in range(1, min(k, top) + 1))  # phi_i = 0 past the order
        if k <= top:
            value = np.where(k <= order, rho[..., k, :], value)
        sequence.append(np.where(order > 0, value, 0.0))
        if k >= top and np.all(np.abs(np.stack(sequence[-max(top, 1):])) < NEGLIGIBLE_CORRELATION):
            break
    return np.stack(sequence, axis=-2) * gamma[..., :1, :]


def _toeplitz_apply(autocovariance, a, mask):
    """``Sigma a`` for ``a`` ``(..., F, S, C, k)``, Sigma the block-Toeplitz residual
    covariance of every flight and channel (`autocovariance` ``(..., L + 1, C)``),
    between measured stations only."""
    out = autocovariance[..., None, :1, :, None] * a
    n = a.shape[-3]
    for k in range(1, min(autocovariance.shape[-2], n)):
        g = autocovariance[..., None, k: k + 1, :, None]
        out[..., : n - k, :, :] += g * a[..., k:, :, :]
        out[..., k:, :, :] += g * a[..., : n - k, :, :]
    return out * mask[..., None]


def residual_autocovariance(r, mask, basis, order, iterations: int = 30):
    """Each channel's residual autocovariance at lags 0..L ``(..., L + 1, C)``: the
    AR model of `order` whose *expected* sample autocovariances of the fit's
    residuals equal the observed ones at lags 0..order.

    The residuals are ``M e``, ``M = I - Q Q^T`` (`basis` Q ``(..., F, S, C, k)``:
    the Jacobian's column span), so a fit absorbs part of the noise: at lag-1
    correlation 0.9 and 120 stations the raw estimates came out at 0.79 and 0.61 of
    the variance. ``E[sample autocovariance at lag k] = tr(L_k M Sigma M) / n`` (L_k:
    pairs k stations apart) is matched by fixed-point iteration on the model's
    autocovariances, each step refitting the AR model (Yule-Walker)."""
    top = int(min(MAX_AR_ORDER, max(r.shape[-2] - 2, 0)))
    count = np.maximum(np.sum(mask, axis=(-3, -2)), 1).astype(float)[..., None, :]
    pairs = np.stack([_pair_sums(mask * 1.0, mask * 1.0, k, -2) for k in range(top + 1)], axis=-2)
    observed = np.stack([_pair_sums(r, r, k, -2) for k in range(top + 1)], axis=-2) / count
    model = observed.copy()
    for _ in range(iterations):
        sequence = _ar_autocovariance(model, order, r.shape[-2])
        lags = np.zeros(model.shape)
        width = min(sequence.shape[-2], top + 1)
        lags[..., :width, :] = sequence[..., :width, :]
        y = _toeplitz_apply(sequence, basis, mask)  # Sigma Q
        b = np.einsum("...fsck,...fscl->...kl", basis, y)  # Q^T Sigma Q
        qb = np.einsum("...fsck,...kl->...fscl", basis, b)  # Q B
        expected = np.stack([pairs[..., k, :] * lags[..., k, :]
                             - np.sum(_pair_sums(y, basis, k, -3) + _pair_sums(basis, y, k, -3), axis=-1)
                             + np.sum(_pair_sums(qb, basis, k, -3), axis=-1)
                             for k in range(top + 1)], axis=-2) / count
        step = (observed - expected) * count / np.maximum(pairs, 1.0)
        model = lags + step
        model[..., 0, :] = np.maximum(model[..., 0, :], 1e-12 * np.maximum(observed[..., 0, :], 1e-300))
        if np.all(np.abs(step) <= 1e-6 * model[..., :1, :]):
            break
    return _ar_autocovariance(model, order, r.shape[-2])


def toeplitz_gram(jacobian, autocovariance):
    """``sum over flights and channels of J_fc^T Sigma_c J_fc`` ``(..., p, p)`` for the
    Jacobian ``(..., F, S, C, p)`` (0 where not measured) and each channel's residual
    autocovariance at lags 0..L ``(..., L + 1, C)``."""
    everywhere = np.ones(jacobian.shape[:-1], bool)
    return np.einsum("...fscp,...fscq->...pq", jacobian, _toeplitz_apply(autocovariance, jacobian, everywhere))
