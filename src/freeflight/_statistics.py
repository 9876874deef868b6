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
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._policy import RANK_TOLERANCE

#: A component of a null-space vector above this names an unknown taking part in
#: an undetermined combination.
INVOLVED = 0.1


@dataclasses.dataclass(frozen=True)
class Statistics:
    """Goodness of fit and uncertainty of one fit or a batch (leading axes alike).

    ``ssr``, ``n_observations``, ``dof``, ``sd``; ``covariance`` ``(..., p, p)``;
    ``stderr`` ``(..., p)`` (NaN where undetermined); ``determined`` ``(..., p)``;
    ``null_space`` ``(..., p, p)`` rows of right singular vectors with ``null``
    ``(..., p)`` marking those of undetermined combinations.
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


def statistics(residuals, jacobian, n_observations) -> Statistics:
    """The `Statistics` of fits with `residuals` ``(..., m)`` (0 where not measured)
    and their Jacobian ``(..., m, p)`` with respect to the free unknowns."""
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
        _, singular, vt = np.linalg.svd(jacobian / norms, full_matrices=False)
        keep = singular > RANK_TOLERANCE * singular[..., :1]
        inverse = np.einsum("...kp,...k,...kq->...pq", vt, np.where(keep, 1.0 / np.where(keep, singular, 1.0) ** 2, 0.0),
                            vt)
        scale = norms[..., 0, :]
        covariance = sd[..., None, None] ** 2 * inverse / (scale[..., :, None] * scale[..., None, :])
        undetermined = np.einsum("...k,...kp->...p", ~keep, np.abs(vt) > INVOLVED) > 0
        stderr = np.where(undetermined, np.nan, np.sqrt(np.clip(np.diagonal(covariance, axis1=-2, axis2=-1), 0, None)))
    return Statistics(ssr, n_observations, dof, sd, covariance, stderr, ~undetermined, vt, ~keep)
