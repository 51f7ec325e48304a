"""The function Kriging's theta search minimises: log psi(theta) and its gradient in log theta.

psi(theta) = |R|^(1/m) * sum_k sigma2_k (DACE, Lophaven et al. 2002, IMM-TR-2002-12) for fixed
standardised samples. This is the optimiser's inner loop (hundreds of calls per fit on
200 x 200 matrices), so it calls LAPACK directly on preallocated Fortran-ordered buffers
instead of going through scipy.linalg's checking wrappers:

- R's strict lower triangle is held as a vector over the pairs (i > j) in column-major
  order, so scattering it into (and gathering R^-1 from) a Fortran m x m buffer walks
  contiguous runs of memory;
- C = chol(R) (dpotrf, in place), [Ft | Yt] = C^-1 [F | Y] in one dtrtrs, G and Q^T Yt
  from one dgeqrf of [Ft | Yt]; rcond(G) exactly in the 1-norm from G and its p x p
  inverse, as the reference fit computes it, so both refuse the same theta;
- the gradient needs R^-1: the triangular inverse C^-1 is built by 2 x 2 block recursion
  (dtrtri on the leaves, two dtrmm per level), about twice as fast on one thread as
  OpenBLAS's dtrtri at m = 200, then R^-1 = C^-T C^-1 by dlauum (what dpotri does, in
  0.27 ms instead of 0.47 ms), and gamma gamma^T / sum sigma2 is folded in by one dsyrk.
Measured at m = 200, n = 6, one BLAS thread, loaded machine: about 0.7 ms per value and
gradient (1.3 ms through scipy.linalg before), 0.3 ms per value of three outputs sharing
one Cholesky (screening).

The reference fit (Kriging._fit_at) stays on scipy.linalg; both agree to rounding.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import blas, lapack

_RCOND_MIN = 1e-10
# Below this size the recursive inverse hands the block to dtrtri (faster than recursing).
_TRIANGULAR_INVERSE_LEAF = 64


class ConcentratedLikelihood:
    """log psi of DACE's universal Kriging as a function of log theta, for fixed samples.

    xs: m x n standardised inputs; f: m x p regression matrix of xs; nugget: added to R's
    diagonal. Not thread-safe (it reuses work buffers between calls).
    """

    def __init__(self, xs: NDArray[np.float64], f: NDArray[np.float64], nugget: float) -> None:
        m, n = xs.shape
        self.m, self.n, self.p = m, n, f.shape[1]
        # Pairs (i, j), i > j, column by column: j = 0 with i = 1..m-1, then j = 1, ...
        self.pair_j, self.pair_i = np.triu_indices(m, 1)
        self._pair_flat_f = self.pair_j * m + self.pair_i  # element (i, j) of a Fortran m x m array
        self._diag_flat = np.arange(m) * (m + 1)
        diff = xs[self.pair_i] - xs[self.pair_j]
        self.dist2 = np.ascontiguousarray((diff * diff).T)  # n x m(m-1)/2, squared distances per input
        self._diag_value = 1.0 + nugget
        self._f = np.asfortranarray(f, dtype=float)
        self._r_flat = np.empty(m * m)
        self._r = self._r_flat.reshape((m, m), order="F")  # view: LAPACK factorises it in place
        self._g_strict_lower = np.tril_indices(self.p, -1)
        self.n_evaluations = 0  # Cholesky factorisations done

    # ------------------------------------------------------------------ pieces
    def correlation_lower(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """R's strict lower triangle in pair order (pair_i, pair_j)."""
        r_lower = (-theta) @ self.dist2
        return np.exp(r_lower, out=r_lower)

    def _cholesky(self, r_lower: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Lower Cholesky factor of R in the work buffer (upper triangle: stale), None if not PD."""
        self.n_evaluations += 1
        self._r_flat[self._pair_flat_f] = r_lower
        self._r_flat[self._diag_flat] = self._diag_value
        chol, info = lapack.dpotrf(self._r, lower=1, clean=0, overwrite_a=1)
        return chol if info == 0 else None

    def _trend(
        self, chol: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """rho = Yt - Ft beta and sigma2 (per column of y), None if rcond(G) is too small."""
        p = self.p
        rhs = np.empty((self.m, p + y.shape[1]), order="F")
        rhs[:, :p] = self._f
        rhs[:, p:] = y
        solved, info = lapack.dtrtrs(chol, rhs, lower=1, overwrite_b=1)
        if info != 0:
            return None
        ft, yt = solved[:, :p], solved[:, p:]
        # QR of [Ft | Yt]: its first p rows are [G | Q^T Yt] (Householder reflectors of Ft
        # applied to Yt), so Q is never formed.
        qr, _, _, info = lapack.dgeqrf(solved)
        if info != 0:
            return None
        g = qr[:p, :p].copy(order="F")
        g[self._g_strict_lower] = 0.0  # below the diagonal: Householder vectors
        g_inv, info = lapack.dtrtri(g, lower=0)
        if info != 0:
            return None
        norm_g = np.abs(g).sum(axis=0).max()
        norm_g_inv = np.abs(g_inv).sum(axis=0).max()
        if not norm_g * norm_g_inv * _RCOND_MIN <= 1.0:  # rcond = 1 / cond_1(G) < 1e-10 (or NaN)
            return None
        beta, info = lapack.dtrtrs(g, qr[:p, p:], lower=0)  # beta = G^-1 Q^T Yt
        if info != 0:
            return None
        rho = yt - ft @ beta
        return rho, np.einsum("ij,ij->j", rho, rho) / self.m

    @staticmethod
    def _log_det_root(chol: NDArray[np.float64]) -> float:
        """log |R|^(1/m) = (2/m) sum log C_ii."""
        diag = chol.diagonal()
        return 2.0 * float(np.sum(np.log(diag))) / diag.shape[0]

    # ------------------------------------------------------------------ public
    def log_det_and_sigma2(
        self, log_theta: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[float, NDArray[np.float64]] | None:
        """(log |R|^(1/m), sigma2 per column of y) at exp(log_theta): one Cholesky shared by
        all columns (screening several outputs at once). None where the fit is refused."""
        chol = self._cholesky(self.correlation_lower(np.exp(log_theta)))
        if chol is None:
            return None
        trend = self._trend(chol, y)
        if trend is None:
            return None
        return self._log_det_root(chol), trend[1]

    def log_psi_and_gradient(
        self, log_theta: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[float, NDArray[np.float64]] | None:
        """log psi (outputs y share theta) and d log psi / d log theta; None where refused.

        d log|R|^(1/m) = (1/m) tr(R^-1 dR) and d sum sigma2 = -(1/m) sum_k gamma_k^T dR gamma_k
        (envelope theorem: beta is optimal), dR/dtheta_j = -D_j o R, gamma = C^-T rho. Both
        are sums over symmetric matrices with D_jj = 0: twice their strict lower triangles:
        d log psi / d theta_j = (2/m) sum_(i>l) D_j,il R_il (gamma gamma^T / sum sigma2 - R^-1)_il."""
        theta = np.exp(log_theta)
        r_lower = self.correlation_lower(theta)
        chol = self._cholesky(r_lower)
        if chol is None:
            return None
        trend = self._trend(chol, y)
        if trend is None:
            return None
        rho, sigma2 = trend
        sum_sigma2 = float(np.sum(sigma2))
        if not sum_sigma2 > 0:
            return None
        log_psi = self._log_det_root(chol) + math.log(sum_sigma2)
        gamma, info = lapack.dtrtrs(chol, rho, lower=1, trans=1)
        if info != 0:
            return None
        r_inv = inverse_from_cholesky(chol)  # chol is not needed any more: overwritten
        if r_inv is None:
            return None
        # lower triangle of R^-1 - gamma gamma^T / sum sigma2 (one rank-q update), then
        # weights = -(that) o R on the pairs
        r_inv = blas.dsyrk(-1.0 / sum_sigma2, gamma, beta=1.0, c=r_inv, lower=1, overwrite_c=1)
        weights = r_inv.reshape(-1, order="F")[self._pair_flat_f]
        weights *= r_lower
        grad_theta = self.dist2 @ weights
        grad_theta *= (-2.0 / self.m) * theta
        return log_psi, grad_theta


def _lower_triangular_inverse(c: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Lower triangle of the inverse of a nonsingular lower triangular matrix (Fortran
    order), None if singular. Reads only c's lower triangle; the result's upper triangle is
    unspecified (callers read only lower triangles).

    [[A, 0], [B, D]]^-1 = [[A^-1, 0], [-D^-1 B A^-1, D^-1]], recursively."""
    m = c.shape[0]
    if m <= _TRIANGULAR_INVERSE_LEAF:
        inv, info = lapack.dtrtri(c, lower=1)
        return inv if info == 0 else None
    h = m // 2
    a_inv = _lower_triangular_inverse(np.asfortranarray(c[:h, :h]))
    d_inv = _lower_triangular_inverse(np.asfortranarray(c[h:, h:]))
    if a_inv is None or d_inv is None:
        return None
    off = blas.dtrmm(-1.0, d_inv, np.asfortranarray(c[h:, :h]), lower=1, overwrite_b=1)
    off = blas.dtrmm(1.0, a_inv, off, side=1, lower=1, overwrite_b=1)
    out = np.empty((m, m), order="F")
    out[:h, :h] = a_inv
    out[h:, h:] = d_inv
    out[h:, :h] = off
    return out


def inverse_from_cholesky(chol: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Lower triangle of R^-1 = C^-T C^-1 from the lower Cholesky factor C (what dpotri
    computes); reads only C's lower triangle, the result's upper triangle is unspecified."""
    c_inv = _lower_triangular_inverse(chol)
    if c_inv is None:
        return None
    r_inv, info = lapack.dlauum(c_inv, lower=1, overwrite_c=1)
    return r_inv if info == 0 else None
