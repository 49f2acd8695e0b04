"""Exact Gaussian-process regression with the squared-exponential kernel (paper eqs. 7-10), float64.

Kernel (eq. 9):      k(s1, s2) = sigma_p^2 exp(-||s1 - s2||^2 / (2 l^2))   (ARD: one l per input dim)
Posterior (eqs. 7-8): mu(S*)  = K*S (K + sigma_n^2 I)^-1 A
                      var(S*) = k(S*, S*) - K*S (K + sigma_n^2 I)^-1 KS*
NLL (eq. 10), summed over the m output columns of A (one kernel shared by all action dimensions):
    L = 1/2 tr(A^T Ky^-1 A) + m/2 log|Ky| + H m / 2 log 2 pi,  Ky = K + sigma_n^2 I,
    log|Ky| = 2 sum log diag(chol(Ky))   (the public code summed the diagonal without the log).

Ky is factorised once (Cholesky, with diagonal jitter escalation); prediction keeps alpha = Ky^-1 A and
W = chol(Ky)^-1 so that a query is two mat-vecs: mu = k*^T alpha, var = sigma_p^2 - ||W k*||^2.
Hyper-parameters are fitted in log space by L-BFGS-B with box bounds (scipy), from the analytic gradient
dL/dtheta = 1/2 tr((m Ky^-1 - alpha alpha^T) dKy/dtheta).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from gpdp.errors import GPDPError

JITTERS = (0.0, 1e-10, 1e-8, 1e-6, 1e-4, 1e-3)  # relative to mean diagonal of K
# log-space bounds: noise variance >= 1e-6, signal variance in [1e-4, 1e2], lengthscale in [1e-2, 1e3]
LOG_NOISE_VAR_BOUNDS = (np.log(1e-6), np.log(1e1))
LOG_SIGNAL_VAR_BOUNDS = (np.log(1e-4), np.log(1e2))
LOG_LENGTHSCALE_BOUNDS = (np.log(1e-2), np.log(1e3))


class GPError(GPDPError):
    """The GP could not be factorised or fitted."""


@dataclass(frozen=True)
class GPHyperparameters:
    noise_variance: float  # sigma_n^2
    signal_variance: float  # sigma_p^2
    lengthscale: np.ndarray  # () isotropic or (d,) ARD

    def to_dict(self) -> dict:
        return {"noise_variance": float(self.noise_variance), "signal_variance": float(self.signal_variance),
                "lengthscale": np.asarray(self.lengthscale, np.float64).tolist()}


def sq_dists(x1: np.ndarray, x2: np.ndarray, lengthscale) -> np.ndarray:
    """||x1/l - x2/l||^2 for every pair: (n1, d), (n2, d) -> (n1, n2), clipped at 0."""
    a = x1 / lengthscale
    b = x2 / lengthscale
    d = np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d, 0.0)


def se_kernel(x1: np.ndarray, x2: np.ndarray, signal_variance: float, lengthscale) -> np.ndarray:
    """Eq. 9."""
    return signal_variance * np.exp(-0.5 * sq_dists(x1, x2, lengthscale))


def cholesky_with_jitter(k: np.ndarray) -> tuple[np.ndarray, float]:
    """Lower Cholesky factor of k, adding jitter * mean(diag) until it succeeds."""
    scale = float(np.mean(np.diag(k)))
    for j in JITTERS:
        try:
            return scipy.linalg.cholesky(k + (j * scale) * np.eye(len(k)), lower=True, check_finite=True), j * scale
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            continue
        except ValueError as exc:  # non-finite entries
            raise GPError(f"kernel matrix has non-finite entries ({exc})") from None
    raise GPError(f"kernel matrix is not positive definite even with jitter {JITTERS[-1]:g} x mean diagonal; "
                  "check for duplicated inputs or extreme hyper-parameters")


def _inverse_from_cholesky(chol: np.ndarray) -> np.ndarray:
    """Ky^-1 from its lower Cholesky factor by LAPACK potri (2/3 n^3 flops instead of a solve against I)."""
    inv, info = scipy.linalg.lapack.dpotri(chol, lower=1)
    if info != 0:
        raise GPError(f"inverting the kernel matrix failed (LAPACK potri info {info})")
    return np.tril(inv) + np.tril(inv, -1).T


def _triangular_inverse(chol: np.ndarray) -> np.ndarray:
    """L^-1 for lower-triangular L by LAPACK trtri (n^3 / 3 flops)."""
    inv, info = scipy.linalg.lapack.dtrtri(chol, lower=1)
    if info != 0:
        raise GPError(f"inverting the Cholesky factor failed (LAPACK trtri info {info})")
    return np.tril(inv)


def _unpack(theta: np.ndarray, ard_dims: int | None) -> GPHyperparameters:
    ls = np.exp(theta[2:]) if ard_dims else np.exp(theta[2])
    return GPHyperparameters(float(np.exp(theta[0])), float(np.exp(theta[1])), ls)


def _pack(hp: GPHyperparameters) -> np.ndarray:
    return np.concatenate([[np.log(hp.noise_variance), np.log(hp.signal_variance)],
                           np.log(np.atleast_1d(hp.lengthscale))])


def negative_log_marginal_likelihood(theta: np.ndarray, x: np.ndarray, y: np.ndarray, ard: bool = False,
                                     with_grad: bool = True):
    """Eq. 10 summed over the columns of y, and its gradient w.r.t. theta = log(sn2, sp2, l...)."""
    hp = _unpack(theta, x.shape[1] if ard else None)
    n, m = y.shape
    kf = se_kernel(x, x, hp.signal_variance, hp.lengthscale)
    ky = kf + hp.noise_variance * np.eye(n)
    chol, _ = cholesky_with_jitter(ky)
    alpha = scipy.linalg.cho_solve((chol, True), y)
    nll = 0.5 * np.sum(y * alpha) + m * np.sum(np.log(np.diag(chol))) + 0.5 * n * m * np.log(2 * np.pi)
    if not with_grad:
        return nll
    ky_inv = _inverse_from_cholesky(chol)
    w = m * ky_inv - alpha @ alpha.T  # dL/dtheta = 1/2 sum(w * dKy/dtheta)
    grad = np.empty_like(theta)
    grad[0] = 0.5 * hp.noise_variance * np.trace(w)
    grad[1] = 0.5 * np.sum(w * kf)
    if ard:
        wk = w * kf
        for j in range(x.shape[1]):
            dj = (x[:, j:j + 1] - x[:, j:j + 1].T) ** 2 / hp.lengthscale[j] ** 2
            grad[2 + j] = 0.5 * np.sum(wk * dj)
    else:
        grad[2] = 0.5 * np.sum(w * kf * sq_dists(x, x, hp.lengthscale))
    return nll, grad


def initial_hyperparameters(x: np.ndarray, y: np.ndarray, ard: bool = False) -> GPHyperparameters:
    """Median heuristic lengthscale, target variance as signal variance, 10 % of it as noise."""
    sub = x[:: max(1, len(x) // 500)]
    d = np.sqrt(sq_dists(sub, sub, 1.0))
    med = float(np.median(d[d > 0])) if np.any(d > 0) else 1.0
    sp2 = float(max(np.var(y), 1e-3))
    ls = np.full(x.shape[1], med) if ard else med
    return GPHyperparameters(0.1 * sp2, sp2, ls)


@dataclass
class ExactGP:
    """A fitted GP: training inputs, hyper-parameters and the cached factorisation."""

    x: np.ndarray  # (n, d) float64
    y: np.ndarray  # (n, m) float64
    hyper: GPHyperparameters
    alpha: np.ndarray  # (n, m) Ky^-1 y
    chol_inv: np.ndarray  # (n, n) L^-1, Ky = L L^T
    jitter: float
    nll: float

    @classmethod
    def from_hyperparameters(cls, x: np.ndarray, y: np.ndarray, hyper: GPHyperparameters) -> ExactGP:
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        if y.ndim == 1:
            y = y[:, None]
        _check_inputs(x, y)
        n = len(x)
        ky = se_kernel(x, x, hyper.signal_variance, hyper.lengthscale) + hyper.noise_variance * np.eye(n)
        chol, jitter = cholesky_with_jitter(ky)
        alpha = scipy.linalg.cho_solve((chol, True), y)
        chol_inv = _triangular_inverse(chol)
        nll = 0.5 * np.sum(y * alpha) + y.shape[1] * np.sum(np.log(np.diag(chol))) + 0.5 * n * y.shape[1] * np.log(
            2 * np.pi)
        return cls(x, y, hyper, alpha, chol_inv, jitter, float(nll))

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, ard: bool = False, max_iter: int = 200,
            init: GPHyperparameters | None = None, signal_variance: float | None = None) -> ExactGP:
        """Minimise eq. 10 over log hyper-parameters with L-BFGS-B (bounded), then factorise once.

        `signal_variance` fixes sigma_p^2 (the authors' code fixes sigma_p = 2, i.e. 4) and fits only the noise
        variance and the lengthscale(s); None fits all three (eq. 10 over omega = {sigma_n, sigma_p, l}).
        """
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        if y.ndim == 1:
            y = y[:, None]
        _check_inputs(x, y)
        if signal_variance is not None and not (np.isfinite(signal_variance) and signal_variance > 0):
            raise GPError(f"a fixed signal variance must be a positive number, got {signal_variance!r}")
        hp0 = init or initial_hyperparameters(x, y, ard)
        if signal_variance is not None:
            hp0 = GPHyperparameters(hp0.noise_variance, float(signal_variance), hp0.lengthscale)
        theta0 = _pack(hp0)
        bounds = [LOG_NOISE_VAR_BOUNDS, LOG_SIGNAL_VAR_BOUNDS] + [LOG_LENGTHSCALE_BOUNDS] * (len(theta0) - 2)
        free = np.ones(len(theta0), bool)
        if signal_variance is not None:
            free[1] = False  # held at log(signal_variance), outside the optimiser's bounds if need be
            bounds[1] = (theta0[1], theta0[1])
        lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
        theta0 = np.clip(theta0, lo, hi)

        def objective(t_free):
            theta = theta0.copy()
            theta[free] = t_free
            nll, grad = negative_log_marginal_likelihood(theta, x, y, ard, True)
            return nll, grad[free]

        res = scipy.optimize.minimize(objective, theta0[free], jac=True, method="L-BFGS-B",
                                      bounds=[b for b, f in zip(bounds, free, strict=True) if f],
                                      options={"maxiter": max_iter})
        if not np.all(np.isfinite(res.x)):
            raise GPError("GP hyper-parameter fit diverged (non-finite hyper-parameters)")
        theta = theta0.copy()
        theta[free] = res.x
        return cls.from_hyperparameters(x, y, _unpack(theta, x.shape[1] if ard else None))

    def predict(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """xs (k, d) -> mean (k, m), latent variance (k,) (eqs. 7-8)."""
        xs = np.asarray(xs, np.float64)
        ks = se_kernel(xs, self.x, self.hyper.signal_variance, self.hyper.lengthscale)  # (k, n)
        mean = ks @ self.alpha
        v = ks @ self.chol_inv.T
        var = np.maximum(self.hyper.signal_variance - np.sum(v * v, axis=1), 0.0)
        return mean, var


def _check_inputs(x: np.ndarray, y: np.ndarray) -> None:
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise GPError(f"GP needs x (n, d) and y (n, m) with the same n, got {x.shape} and {y.shape}")
    if len(x) == 0:
        raise GPError("GP needs at least one training point")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise GPError("GP training data has NaN or infinite values")
