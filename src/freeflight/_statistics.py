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
over the flights): its order 0..`MAX_AR_ORDER` chosen by BIC (Yule-Walker), its
parameters by restricted maximum likelihood given the fit (`residual_models`:
a fit absorbs part of the noise, which the residuals alone understate), and the
covariance becomes the sandwich

    C = (J^T J)^-1  [sum over flights and channels of  J_fc^T Sigma_c J_fc]  (J^T J)^-1

with ``Sigma_c`` channel c's residual covariance between stations (the AR model's;
for known sigmas its correlation only): the correction of Morelli & Klein (1997;
SIDPAC's ``m_colores``) with the residual autocorrelation of a fitted model instead
of the raw sample one. Where every channel's order is 0 (white residuals),
``stderr`` is the white-noise value; ``stderr_white`` always is.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import _blocks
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
    stderr_dof: np.ndarray | None = None  # (..., p) degrees of freedom of each variance (n - p for white residuals)
    correlation: np.ndarray | None = None  # (..., L + 1, C) each channel's residual autocorrelation at lags 0..L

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


def statistics(residuals, jacobian, n_observations, *, scaled: bool = True, layout=None, blocks=None) -> Statistics:
    """The `Statistics` of fits with `residuals` ``(..., m)`` (0 where not measured)
    and their Jacobian ``(..., m, p)`` with respect to the free unknowns.

    `scaled`: the covariance is rescaled by ``sd^2`` (estimated noise); False for
    known sigmas. `layout`: ``(F, S, C)``, the residual vector's flights, stations
    and channels (``m = F S C``), for the covariance of colored residuals (see the
    module docstring); None treats the residuals as white. `blocks`: the block-arrow
    structure of one joint fit (`freeflight._blocks`): the inverse and null space
    come from its blocks, not from an SVD of the whole Jacobian (which a colored
    residual model still takes); the Jacobian may then be in flight blocks
    ``(F, n, K)``."""
    residuals = np.asarray(residuals, dtype=float)
    jacobian = np.asarray(jacobian, dtype=float)
    n_observations = np.asarray(n_observations)
    local = blocks is not None and jacobian.ndim == 3  # in flight blocks (F, n, K)
    p = blocks.n_free if local else jacobian.shape[-1]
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
        if local or (blocks is not None and jacobian.ndim == 2):  # never the whole (m, p) matrix at once
            js, jo = (np.where(np.isfinite(a), a, 0.0)
                      for a in (blocks.split_local(jacobian) if local else blocks.split(jacobian)))
            ns, no = column_norms(js, (0, 1)), column_norms(jo, (1,))
            js, jo = js / ns, jo / no[:, None, :]
            scale = blocks.scatter(ns, no)
            inverse, vt, null = _blocks.inverse_and_null_space(blocks, js, jo)
            keep, u = ~null, None
            rows_used = (np.any(js != 0, axis=-1) | np.any(jo != 0, axis=-1)).ravel()
        else:
            jacobian = np.where(np.isfinite(jacobian), jacobian, 0.0)
            scale = column_norms(jacobian, (-2,))
            u, singular, vt = np.linalg.svd(jacobian / scale[..., None, :], full_matrices=False)
            keep = singular > RANK_TOLERANCE * singular[..., :1]
            inverse = np.einsum("...kp,...k,...kq->...pq", vt,
                                np.where(keep, 1.0 / np.where(keep, singular, 1.0) ** 2, 0.0), vt)
            rows_used = np.any(jacobian != 0, axis=-1)
        variance = sd**2 if scaled else np.ones_like(sd)
        covariance = variance[..., None, None] * inverse / (scale[..., :, None] * scale[..., None, :])
        undetermined = np.einsum("...k,...kp->...p", ~keep, np.abs(vt) > INVOLVED) > 0

        def errors(cov):
            return np.where(undetermined, np.nan, np.sqrt(np.clip(np.diagonal(cov, axis1=-2, axis2=-1), 0, None)))

        white = errors(covariance)
        order = lag1 = None
        stderr_dof = np.broadcast_to(dof[..., None], white.shape).astype(float)
        correlation = None
        if layout is not None:
            shape = residuals.shape[:-1] + tuple(layout)
            r = residuals.reshape(shape)
            mask = (r != 0) | rows_used.reshape(shape)
            if u is None:  # P's rows by blocks: P[t, t'] = left[t] . right[t'] within a flight
                left, right = _blocks.projection_rows(blocks, js, jo, inverse)
                left, right = (a.reshape(shape + a.shape[-1:]) for a in (left, right))
            else:
                left = right = (u * keep[..., None, :]).reshape(shape + (u.shape[-1],))
            order, lag1 = residual_orders(r, mask, projection_lags(left, right, r.shape[-2]))
            if np.any(order > 0):
                if local:
                    jacobian = _blocks.dense(blocks, jacobian)
                if u is None:  # the residual model needs the columns' span
                    jacobian = np.where(np.isfinite(jacobian), jacobian, 0.0)
                    u, singular, _ = np.linalg.svd(jacobian / scale[..., None, :], full_matrices=False)
                    u = u * (singular > RANK_TOLERANCE * singular[..., :1])[..., None, :]
                else:
                    u = u * keep[..., None, :]
                basis = u.reshape(shape + (u.shape[-1],))  # the columns' span, orthonormal
                jn = (jacobian / scale[..., None, :]).reshape(shape + (p,))

                autocovariance, fits = residual_models(r, mask, basis, order)
                grams = lag_grams(jn, min(2 * autocovariance.shape[-2] + 8, jn.shape[-3] - 1))

                # The sandwich's diagonal is linear in the autocovariance: per lag and
                # channel, diag(A G_kc A) / scale^2 (A the normalised inverse).
                spread = inverse[..., None, None, :, :]
                diagonals = np.sum((spread @ grams) * spread, axis=-1) / (scale**2)[..., None, None, :]

                def sandwich(autocovariance, index=()):
                    """The colored-residual covariance of the fits (of fit `index`)."""
                    middle = _weighted_grams(grams[index], _relative(autocovariance, scaled))
                    return inverse[index] @ middle @ inverse[index] / (scale[index][..., :, None] * scale[index][..., None, :])

                def variances(autocovariance, index):
                    """The sandwich's diagonal (of fit `index`) alone."""
                    return _weighted_grams(diagonals[index][..., None], _relative(autocovariance, scaled))[..., 0]

                chosen = np.any(order > 0, axis=-1)
                correlation = _relative(autocovariance, False)
                covariance = np.where(chosen[..., None, None], sandwich(autocovariance), covariance)
                stderr_dof = np.where(chosen[..., None], _satterthwaite(jn, fits, order, variances, covariance,
                                                                        stderr_dof), stderr_dof)
        stderr = errors(covariance)
    if correlation is None and order is not None:
        correlation = np.ones(order.shape[:-1] + (1,) + order.shape[-1:])
    return Statistics(ssr, n_observations, dof, sd, covariance, stderr, ~undetermined, vt, ~keep, white, order, lag1,
                      stderr_dof, correlation)


def series_correlation(e, max_order: int = 3) -> np.ndarray:
    """The autocorrelation at lags 0..n-1 of one short series `e` ``(n,)`` (noise
    left after a regression): its AR model of order 0..min(`max_order`, n // 10) by
    BIC (Yule-Walker); ``[1.0]`` when that order is 0 (white)."""
    e = np.asarray(e, dtype=float)
    n = e.size
    top = int(min(max_order, n // 10))
    if top == 0 or not np.any(e):
        return np.ones(1)
    gamma = np.array([e[: n - k] @ e[k:] for k in range(top + 1)])[:, None] / n
    phi, innovation = _levinson(gamma, top)
    bic = n * np.log(np.maximum(innovation[:, 0], 1e-300)) + np.arange(top + 1) * np.log(n)
    order = int(np.argmin(bic))
    if order == 0:
        return np.ones(1)
    eta = np.concatenate([[0.0], np.arctanh([phi[k, k, 0] for k in range(1, order + 1)])])
    return _autocovariance_of(eta, np.array([order]), n)[:, 0]


def stated_sigma_test(chi_square: float, dof: float, correlations) -> tuple[float, float]:
    """``(degrees of freedom, p)`` of the chi-square test of stated sigmas: a fit's
    `chi_square` on `dof` degrees of freedom (n - p), both divided by the largest
    `variance_inflation` of its channels' residual `correlations` (autocorrelations at
    lags 0..L), so that noise correlated along the stations at the stated level is
    not taken for residuals above it (n correlated residuals are worth n / inflation
    independent ones). `fit`'s poor-fit warning and the diagnosis's adequacy both
    test by it."""
    from ._diagnose.stats import chi2_sf

    inflation = max([1.0] + [variance_inflation(c) for c in correlations])
    effective = max(dof / inflation, 1.0)
    return effective, chi2_sf(chi_square / dof * effective, effective)


def variance_inflation(correlation) -> float:
    """``1 + 2 sum_k rho_k`` (at least 1): how many times the variance of a mean of
    many stations exceeds its independent-noise value, for noise of this
    autocorrelation at lags 0..L (AR(1) of lag-1 correlation 0.9: 19). n stations
    are worth n / inflation independent ones."""
    return max(1.0 + 2.0 * float(np.sum(np.asarray(correlation, dtype=float)[1:])), 1.0)


def whiten(values, correlation) -> np.ndarray:
    """``L^-1 values`` for `values` ``(n,)`` or ``(n, k)`` consecutive stations of
    one channel whose residual autocorrelation at lags 0..L is `correlation` (a
    `Statistics.correlation` column; ``[1]`` for white residuals, which come back
    as they are): L the Cholesky factor of their Toeplitz correlation matrix. The
    result is what independent-noise tests may be applied to (its noise is white
    with the residuals' variance)."""
    values = np.asarray(values, dtype=float)
    correlation = np.asarray(correlation, dtype=float)
    n = values.shape[0]
    if correlation.size <= 1 or not np.any(correlation[1:]):
        return values
    column = np.zeros(n)
    column[: min(n, correlation.size)] = correlation[:n]
    lags = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    from scipy.linalg import solve_triangular

    factor = np.linalg.cholesky(column[lags] + 1e-12 * np.eye(n))
    return solve_triangular(factor, values, lower=True)


def _relative(autocovariance, scaled: bool):
    """The autocovariance the sandwich weighs by: as estimated, or (known sigmas,
    ``scaled`` False) its correlation only."""
    if scaled:
        return autocovariance
    return autocovariance / np.maximum(autocovariance[..., :1, :], 1e-300)


def _satterthwaite(jn, fits, order, variances, covariance, white_dof) -> np.ndarray:
    """``(..., p)``: the degrees of freedom of each colored-residual variance
    (Satterthwaite: ``2 v^2 / Var(v)``, ``Var(v) = g^T W g`` with g the gradient of
    the sandwich's diagonal v (`variances(autocovariance, index)`) in the REML
    estimates of the residual model and W their covariance; central differences),
    at most the white-noise ``n - p``."""
    batch = jn.shape[:-4]
    out = np.array(np.broadcast_to(white_dof, batch + jn.shape[-1:]), dtype=float)
    n_stations = jn.shape[-3]
    for index, (eta, w) in zip(np.ndindex(*batch), fits):
        if not np.any(order[index] > 0) or not np.any(w):
            continue
        step = 1e-4
        gradient = []
        for k in range(len(eta)):
            shift = np.eye(len(eta))[k] * step
            up, down = (variances(_autocovariance_of(eta + sign * shift, order[index], n_stations), index)
                        for sign in (1.0, -1.0))
            gradient.append((up - down) / (2 * step))
        gradient = np.array(gradient)  # (eta, p)
        variance = np.diagonal(covariance[index])
        spread = np.einsum("kp,kl,lp->p", gradient, w, gradient)
        with np.errstate(divide="ignore", invalid="ignore"):
            nu = np.where(spread > 0, 2 * variance**2 / spread, np.inf)
        out[index] = np.clip(nu, 1.0, out[index])
    return out


# -- colored residuals ----------------------------------------------------------------------
# Arrays are laid out (..., F, S, C): flights, stations, channels; lags count stations.


def column_norms(a, axes):
    """The norms of the columns of `a` over `axes` (the rows), 1 where a column is 0
    or not finite; a column whose sum of squares overflows is normalised by its
    largest entry first."""
    norms = np.sqrt(np.sum(a**2, axis=axes))
    if not np.all(np.isfinite(norms)):
        peak = np.max(np.abs(a), axis=axes, keepdims=True)
        peak = np.where(peak > 0, peak, 1.0)
        norms = np.where(np.isfinite(norms), norms, np.squeeze(peak, axis=axes) * np.sqrt(np.sum((a / peak) ** 2, axis=axes)))
    return np.where(np.isfinite(norms) & (norms > 0), norms, 1.0)


def _lagged_sum(a, k):
    """``sum over flights and stations s of a[s] * a[s + k]`` of ``a`` ``(..., F, S,
    C)``: ``(..., C)``."""
    n = a.shape[-2]
    return np.sum(a[..., : n - k, :] * a[..., k:, :], axis=(-3, -2))


def residual_orders(r, mask, fitted=None):
    """``(order, lag1)`` ``(..., C)``: each channel's autoregressive order by BIC
    (0..`MAX_AR_ORDER`, Yule-Walker on the sample autocovariances pooled over the
    flights) and its lag-1 sample autocorrelation.

    `fitted` ``(..., L, C)`` (`projection_lags`): ``sum_s P[s, s + k]`` of the fit's
    projection P, per lag k and channel. A fit absorbs part of white noise and leaves
    its residuals correlated, ``E r_s r_{s+k} = sigma^2 (delta_k0 - P[s, s+k])``
    (about -p/n at lag 1: with hundreds of flights each fitting its own initial
    conditions, enough for BIC to choose an order); the autocovariances the order is
    chosen from have that part taken out (the lag-1 correlation reported is the
    sample's)."""
    top = int(min(MAX_AR_ORDER, max(r.shape[-2] - 2, 0)))
    count = np.maximum(np.sum(mask, axis=(-3, -2)), 1).astype(float)
    sums = np.stack([_lagged_sum(r, k) for k in range(top + 1)], axis=-2)
    gamma = sums / count[..., None, :]
    lag1 = gamma[..., 1, :] / np.where(gamma[..., 0, :] > 0, gamma[..., 0, :], 1.0) if top >= 1 else 0 * count
    if fitted is not None and top >= 1:
        sigma2 = sums[..., 0, :] / np.maximum(count - fitted[..., 0, :], 1.0)  # unbiased under white noise
        gamma = np.concatenate([sigma2[..., None, :], (sums[..., 1:, :] + sigma2[..., None, :] * fitted[..., 1:top + 1, :])
                                / count[..., None, :]], axis=-2)
    _, innovation = _levinson(gamma, top)
    bic = count[..., None, :] * np.log(np.maximum(innovation, 1e-300)) + np.arange(top + 1)[:, None] * np.log(count)[
        ..., None, :]
    order = np.where(gamma[..., 0, :] > 0, np.argmin(bic, axis=-2), 0)
    return order, lag1


def projection_lags(left, right, n_stations: int):
    """``sum over flights and stations s of P[s, s + k]`` ``(..., L, C)`` for lags
    k = 0..`MAX_AR_ORDER` (or fewer stations), per channel, with the projection's
    entries within a flight and channel ``P[s, s'] = left[s] . right[s']``
    (``(..., F, S, C, q)``: the orthonormal basis twice, or `freeflight._blocks.projection_rows`)."""
    top = int(min(MAX_AR_ORDER, max(n_stations - 2, 0)))
    return np.stack([np.sum(left[..., : n_stations - k, :, :] * right[..., k:, :, :], axis=(-4, -3, -1))
                     for k in range(top + 1)], axis=-2)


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


def residual_models(r, mask, basis, order):
    """Each channel's residual autocovariance at lags 0..L ``(..., L + 1, C)``: the
    AR model of `order` (``(..., C)``) of restricted maximum likelihood (REML) given
    the fit; and per fit (flattened leading axes) the REML estimates and their
    covariance ``(eta, W)``.

    The residuals are ``M e``, ``M = I - Q Q^T`` (`basis` Q ``(..., F, S, C, k)``: the
    Jacobian's column span), so a fit absorbs part of the noise: at lag-1
    correlation 0.9 and 120 stations, Yule-Walker on the residuals gave 0.79 and
    0.61 of the variance. REML maximises the likelihood of the residuals' part
    orthogonal to the columns, ``-(log|Sigma| + log|Q^T Sigma^-1 Q| + r^T P r)``, P
    the projection of the generalised least squares (Patterson & Thompson 1971),
    with each channel's AR model in its standard deviation and reflection
    coefficients (stationary by construction) and Sigma^-1/2 the exact AR
    prediction-error filter along each flight's measured stations. One small
    optimisation per fit (scipy's L-BFGS-B with the analytic gradient, `_restricted`,
    from Yule-Walker).

    A fit of a batch whose orders are all 0 is white: it gets no REML (its
    autocovariance is 1 at lag 0; `statistics` uses only its correlation, and no
    estimates). In a batch of white-noise flights BIC picks an order for a few (16 of
    400 in B3's homogeneous campaign): the others' REML would be most of
    `fit_batch`'s time."""
    batch = r.shape[:-3]
    white = (np.ones((1, r.shape[-1])), np.zeros(0), np.zeros((0, 0)))
    out = [_reml(r[index], mask[index], basis[index], order[index]) if np.any(order[index] > 0) else white
           for index in np.ndindex(*batch)]
    width = max(a[0].shape[0] for a in out)
    padded = np.stack([np.concatenate([a[0], np.zeros((width - a[0].shape[0],) + a[0].shape[1:])]) for a in out])
    return padded.reshape(batch + padded.shape[1:]), [(eta, w) for _, eta, w in out]


def _reflected(kappa):
    """Levinson-Durbin from reflection coefficients ``(p,)``: the predictor ``phi
    (p + 1, p + 1)`` of every order and the relative innovation variances ``(p + 1,)``."""
    p = len(kappa)
    phi, innovation = np.zeros((p + 1, p + 1)), np.ones(p + 1)
    for k in range(1, p + 1):
        phi[k, 1:k] = phi[k - 1, 1:k] - kappa[k - 1] * phi[k - 1, k - 1:0:-1]
        phi[k, k] = kappa[k - 1]
        innovation[k] = innovation[k - 1] * (1 - kappa[k - 1] ** 2)
    return phi, innovation


def _reflected_derivatives(kappa, phi):
    """The derivatives of `_reflected`'s predictor ``phi`` by each reflection
    coefficient: ``(p, p + 1, p + 1)``, the m-th by ``kappa[m]``."""
    p = len(kappa)
    dphi = np.zeros((p, p + 1, p + 1))
    for k in range(1, p + 1):
        dphi[:, k, 1:k] = dphi[:, k - 1, 1:k] - kappa[k - 1] * dphi[:, k - 1, k - 1:0:-1]
        dphi[k - 1, k, 1:k] -= phi[k - 1, k - 1:0:-1]
        dphi[k - 1, k, k] = 1.0
    return dphi


def _predicted(x, phi):
    """The exact AR prediction of each of ``x`` ``(m, n, k)`` (m series of n
    consecutive values of a stationary series, along axis 1) from the values before
    it: ``sum_j phi[q, j] x[t - j]``, ``q = min(t, p)`` (`_reflected`'s ``phi``
    ``(p + 1, p + 1)``)."""
    p, n = phi.shape[0] - 1, x.shape[1]
    out = np.zeros_like(x)
    for t in range(1, min(p, n)):
        out[:, t] = np.einsum("j,mjk->mk", phi[t, 1:t + 1], x[:, t - 1::-1][:, :t])
    for j in range(1, p + 1 if n > p else 0):
        out[:, p:] += phi[p, j] * x[:, p - j: n - j]
    return out


@dataclasses.dataclass(frozen=True)
class _Series:
    """The series of a restricted likelihood (`_restricted`), those of one channel
    and length stacked: `groups` ``[(channel, x (m, n, 1 + k), rows)]``, ``rows``
    each value's row in the series' concatenation (in the order given)."""

    groups: tuple
    n_rows: int


def _series(data, channels) -> _Series:
    """`_Series` of `data` (each ``(n, 1 + k)``: one flight's residuals in one of
    `channels` at its measured stations, then the columns' span there)."""
    first = np.cumsum([0] + [x.shape[0] for x in data])
    members: dict = {}
    for i, (c, x) in enumerate(zip(channels, data)):
        members.setdefault((int(c), x.shape[0]), []).append(i)
    groups = tuple((c, np.stack([data[i] for i in kept]),
                    np.concatenate([np.arange(first[i], first[i + 1]) for i in kept]))
                   for (c, _), kept in members.items())
    return _Series(groups, int(first[-1]))


def _restricted(theta, series: _Series, order, gradient: bool = False):
    """-2 log restricted likelihood (`residual_models`, up to a constant) of the AR
    models `theta` (per channel of `order`: log standard deviation, then arctanh of
    its reflection coefficients) for `series` (`_series`); with `gradient`,
    ``(value, gradient)``.

    Sigma^-1/2 is the exact AR prediction-error filter, so ``log|Sigma|`` is the sum
    of the log prediction variances, and the whitened series W = [Q~, r~] give
    ``log|Q~^T Q~| + r~^T (I - P) r~`` from one Cholesky of their Gram. The gradient
    is the chain rule through both: with ``A = Q~^T Q~``, ``beta = A^-1 Q~^T r~`` and
    ``e = r~ - Q~ beta``, the derivative by W is ``[2 Q~ A^-1 - 2 e beta^T, 2 e]``,
    and each unknown moves W through the filter's scale and predictor (the
    Levinson-Durbin recursion differentiated, `_reflected_derivatives`). The series
    of one channel and length are filtered together (one stack each)."""
    models, first = [], np.cumsum([0] + [1 + p for p in order[:-1]])  # each channel's first unknown
    for i, p in zip(first, order):
        kappa = np.tanh(theta[i + 1: i + 1 + p])
        models.append((float(np.exp(np.clip(theta[i], -700, 700))), kappa, *_reflected(kappa)))
    w = np.empty((series.n_rows, series.groups[0][1].shape[2]))
    parts, logdet = [], 0.0
    for c, x, rows in series.groups:
        sigma, kappa, phi, innovation = models[c]
        m, n = x.shape[:2]
        q = np.minimum(np.arange(n), len(kappa))
        scale = sigma * np.sqrt(innovation[q])  # each value's prediction standard deviation
        part = (x - _predicted(x, phi)) / scale[:, None]
        w[rows] = part.reshape(m * n, -1)
        parts.append((part, q, scale))
        logdet += m * np.sum(2 * np.log(sigma) + np.log(innovation[q]))
    w = np.concatenate([w[:, 1:], w[:, :1]], axis=1)  # the columns' span, then the residuals
    gram = w.T @ w  # one Cholesky of the Gram: twice as fast as a QR of w here
    diagonal = np.diagonal(gram)
    ridge = np.where(diagonal > 0, 1e-13 * diagonal, 1.0)  # inert (zero) columns
    ridge[-1] = 1e-13 * diagonal[-1] + 1e-300
    lower = np.linalg.cholesky(gram + np.diag(ridge))
    triangle = np.diagonal(lower)
    kept = diagonal[:-1] > 0
    # log|Q^T Sigma^-1 Q| and r^T P r (the residuals' part the columns leave: the last pivot)
    value = logdet + 2 * np.sum(np.log(triangle[:-1][kept])) + triangle[-1] ** 2
    if not gradient:
        return value
    from scipy.linalg.lapack import dtrtri

    k = w.shape[1] - 1
    inverse, info = dtrtri(lower[:k, :k], lower=1) if k else (np.zeros((0, 0)), 0)  # A = L L^T: A^-1 = L^-T L^-1
    if info != 0:
        raise np.linalg.LinAlgError(f"the whitened columns' Cholesky factor is singular (dtrtri info {info})")
    beta = inverse.T @ lower[k, :k]
    e = w[:, k] - w[:, :k] @ beta
    by_w = np.concatenate([2 * e[:, None], 2 * w[:, :k] @ (inverse.T @ inverse) - 2 * np.outer(e, beta)],
                          axis=1)  # in the order of data's columns
    # Per channel, what the gradient needs of its series, summed by the predictor's
    # order q = min(t, p) of each value t: `products[q]`, the whitened values times
    # their derivative by W; `count[q]`, the values; `lagged[q, j]`, that derivative
    # over the value's prediction sd times the value j stations before.
    sums = [(np.zeros(len(kappa) + 1), np.zeros(len(kappa) + 1), np.zeros((len(kappa) + 1,) * 2))
            for _, kappa, *_ in models]
    for (c, x, rows), (part, q, scale) in zip(series.groups, parts):
        (m, n), p = x.shape[:2], len(models[c][1])
        g = by_w[rows].reshape(part.shape)
        products, count, lagged = sums[c]
        along = np.sum(g * part, axis=(0, 2))  # by station: q = t below the order, then p
        head = min(p, n)
        products[:head] += along[:head]
        count[:head] += m
        if n > p:
            products[p] += np.sum(along[p:])
            count[p] += m * (n - p)
        h = g / scale[:, None]
        for t in range(1, min(p, n)):
            lagged[t, 1:t + 1] += np.einsum("mjk,mk->j", x[:, t - 1::-1][:, :t], h[:, t])
        for j in range(1, p + 1 if n > p else 0):
            lagged[p, j] += np.sum(h[:, p:] * x[:, p - j: n - j])
    out = np.zeros(len(theta))
    for (_, kappa, phi, _), (products, count, lagged), i in zip(models, sums, first):
        p = len(kappa)
        out[i] = 2 * np.sum(count) - np.sum(products)
        if p:  # d log innovation[q] / d theta_m = -2 kappa_m for q >= m
            dlog = -2 * kappa[:, None] * (np.arange(p + 1)[None, :] >= np.arange(1, p + 1)[:, None])
            dphi = _reflected_derivatives(kappa, phi) * (1 - kappa**2)[:, None, None]
            out[i + 1: i + 1 + p] = dlog @ count - 0.5 * dlog @ products - np.einsum("mqj,qj->m", dphi, lagged)
    return value, out


def _reml(r, mask, basis, order):
    """`residual_models` of one fit: r, mask ``(F, S, C)``, basis ``(F, S, C,
    k)``, order ``(C,)``; returns the autocovariance ``(L + 1, C)``, the REML estimates
    and their covariance."""
    from scipy.optimize import minimize

    n_flights, n_stations, n_channels = r.shape
    series = [(f, c, np.flatnonzero(mask[f, :, c])) for f in range(n_flights) for c in range(n_channels)]
    series = [(f, c, idx) for f, c, idx in series if idx.size]
    if not series:  # nothing measured (a flight that was not fitted)
        return np.zeros((1, n_channels)), np.zeros(0), np.zeros((0, 0))
    prepared = _series([np.concatenate([r[f, idx, c][:, None], basis[f, idx, c, :]], axis=1) for f, c, idx in series],
                       [c for _, c, _ in series])
    start = []
    for c in range(n_channels):
        values = r[..., c][mask[..., c]]
        start.append(np.log(max(float(np.sqrt(np.mean(values**2))) if values.size else 1.0, 1e-300)))
        if order[c]:
            gamma = np.array([_lagged_sum(r[..., c:c + 1], k)[0] for k in range(order[c] + 1)])
            phi, _ = _levinson(gamma[:, None], int(order[c]))
            start += list(np.arctanh(np.clip([phi[k, k, 0] for k in range(1, order[c] + 1)], -0.99, 0.99)))
    order = [int(o) for o in order]

    def objective(theta, gradient=False):
        return _restricted(theta, prepared, order, gradient)

    start = np.clip(np.nan_to_num(np.array(start)), -700, 700)
    with np.errstate(all="ignore"):
        try:
            solution = minimize(objective, start, args=(True,), jac=True, method="L-BFGS-B").x
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            solution = start
    eta = solution if np.all(np.isfinite(solution)) else start
    return _autocovariance_of(eta, order, n_stations), eta, _estimate_covariance(objective, eta)


def _estimate_covariance(objective, eta) -> np.ndarray:
    """The covariance of REML estimates ``eta``: twice the inverse Hessian of
    `objective` (-2 log restricted likelihood; ``objective(eta, True)`` gives its
    gradient too), by central differences of the gradient (a pseudo-inverse where
    it is singular; zeros where it cannot be formed)."""
    k, step = len(eta), 1e-4
    hessian = np.zeros((k, k))
    with np.errstate(all="ignore"):
        try:
            for i in range(k):
                e_i = np.eye(k)[i] * step
                hessian[i] = (objective(eta + e_i, True)[1] - objective(eta - e_i, True)[1]) / (2 * step)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            return np.zeros((k, k))
    hessian = 0.5 * (hessian + hessian.T)
    if not np.all(np.isfinite(hessian)):
        return np.zeros((k, k))
    return 2 * np.linalg.pinv(hessian)


def _autocovariance_of(eta, order, n_stations: int) -> np.ndarray:
    """``(L + 1, C)``: each channel's autocovariance at lags 0..L of the AR models
    ``eta`` (per channel: log standard deviation, then the order's reflection
    coefficients as arctanh), until the correlation falls below
    `NEGLIGIBLE_CORRELATION`."""
    columns, i = [], 0
    for c in range(len(order)):
        sigma = float(np.exp(np.clip(eta[i], -700, 700)))
        kappa = np.tanh(eta[i + 1: i + 1 + order[c]])
        i += 1 + int(order[c])
        phi, innovation = _reflected(kappa)
        p, rho, small = len(kappa), [1.0], 0  # small: how many of the last values are negligible
        predictor = [float(a) for a in phi[p, 1:]]  # Python floats: the loop's arithmetic, not NumPy's per-scalar calls
        for k in range(1, n_stations):
            if k <= p:  # the autocorrelations of the reflections (Levinson-Durbin run backwards)
                value = float(kappa[k - 1] * innovation[k - 1] + sum(phi[k - 1, j] * rho[k - j] for j in range(1, k)))
            else:  # the AR recursion, sum_j phi[p, j] rho[k - j]
                value = 0.0
                for a, previous in zip(predictor, rho[: k - p - 1: -1]):
                    value += a * previous
            rho.append(value)
            small = small + 1 if abs(value) < NEGLIGIBLE_CORRELATION else 0
            if k >= p and small >= max(p, 1):
                break
        columns.append(np.array(rho) * sigma**2)
    width = max(len(col) for col in columns)
    return np.stack([np.concatenate([col, np.zeros(width - len(col))]) for col in columns], axis=-1)


def lag_grams(jacobian, lags: int) -> np.ndarray:
    """``(..., lags + 1, C, p, p)``: per channel, ``sum J_s J_s^T`` (lag 0) and ``sum
    (J_s J_{s+k}^T + J_{s+k} J_s^T)`` over flights and stations s (lag k) of the
    Jacobian ``(..., F, S, C, p)``: the sandwich's middle is their sum weighted by
    the residual autocovariance (`_weighted_grams`)."""
    n = jacobian.shape[-3]
    by_channel = np.moveaxis(jacobian, -2, -4)  # (..., C, F, S, p)

    def products(a, b):  # sum over flights and stations of a^T b, per channel: (..., C, p, p)
        flat = a.shape[:-3] + (-1, a.shape[-1])
        return np.swapaxes(a.reshape(flat), -1, -2) @ b.reshape(flat)

    grams = [products(by_channel, by_channel)]
    for k in range(1, lags + 1):
        cross = products(by_channel[..., : n - k, :], by_channel[..., k:, :])
        grams.append(cross + np.swapaxes(cross, -1, -2))
    return np.stack(grams, axis=-4)


def _weighted_grams(grams, autocovariance) -> np.ndarray:
    """``sum_k,c autocovariance[k, c] grams[k, c]`` ``(..., p, p)``, the lags beyond
    either's length left out (`lag_grams` is made longer than the models need)."""
    width = min(grams.shape[-4], autocovariance.shape[-2])
    return np.einsum("...kc,...kcpq->...pq", autocovariance[..., :width, :], grams[..., :width, :, :, :], optimize=True)
