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

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
from threadpoolctl import threadpool_limits

from gpdp.errors import GPDPError

JITTERS = (0.0, 1e-10, 1e-8, 1e-6, 1e-4, 1e-3)  # relative to mean diagonal of K
# log-space bounds: noise variance >= 1e-6, signal variance in [1e-4, 1e2], lengthscale in [1e-2, 1e3]
LOG_NOISE_VAR_BOUNDS = (np.log(1e-6), np.log(1e1))
LOG_SIGNAL_VAR_BOUNDS = (np.log(1e-4), np.log(1e2))
LOG_LENGTHSCALE_BOUNDS = (np.log(1e-2), np.log(1e3))


# BLAS threads of every GP factorisation and fit, whatever the machine or process. OpenBLAS (and MKL) split a
# Cholesky or a product into one block per thread, so the last bits of K^-1 depend on the thread count: a sweep
# worker pinned to one core and a plain process on the same machine gave guidance posteriors that differ in
# hundreds of float32 entries, and a GP refitted in one differed from the same GP fitted in the other (the
# returns of one agent differed by 5 %). Two is the count every committed result was evaluated with. (On one
# core the second thread's spinning made a fit 27x slower; gpdp/blas.py shortens the wait, same bits.)
GP_BLAS_THREADS = 2


def fixed_blas_threads(fn):
    """Run `fn` with exactly GP_BLAS_THREADS BLAS threads (see above), restoring the count afterwards."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=GP_BLAS_THREADS, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapper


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


def _check_signal_variance(signal_variance: float | None) -> None:
    if signal_variance is not None and not (np.isfinite(signal_variance) and signal_variance > 0):
        raise GPError(f"a fixed signal variance must be a positive number, got {signal_variance!r}")


def _fit_start(hp0: GPHyperparameters, signal_variance: float | None):
    """theta0 (log hyper-parameters, clipped into the bounds), L-BFGS-B bounds and the mask of free entries;
    `signal_variance` holds sigma_p^2 fixed (outside the optimiser's bounds if need be)."""
    _check_signal_variance(signal_variance)
    if signal_variance is not None:
        hp0 = GPHyperparameters(hp0.noise_variance, float(signal_variance), hp0.lengthscale)
    theta0 = _pack(hp0)
    bounds = [LOG_NOISE_VAR_BOUNDS, LOG_SIGNAL_VAR_BOUNDS] + [LOG_LENGTHSCALE_BOUNDS] * (len(theta0) - 2)
    free = np.ones(len(theta0), bool)
    if signal_variance is not None:
        free[1] = False
        bounds[1] = (theta0[1], theta0[1])
    lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
    return np.clip(theta0, lo, hi), bounds, free


def _minimize(objective, theta0: np.ndarray, bounds: list, free: np.ndarray, max_iter: int, what: str) -> np.ndarray:
    """L-BFGS-B over the free entries of theta; the full theta at the optimum."""
    res = scipy.optimize.minimize(objective, theta0[free], jac=True, method="L-BFGS-B",
                                  bounds=[b for b, f in zip(bounds, free, strict=True) if f],
                                  options={"maxiter": max_iter})
    if not np.all(np.isfinite(res.x)):
        raise GPError(f"{what} hyper-parameter fit diverged (non-finite hyper-parameters)")
    theta = theta0.copy()
    theta[free] = res.x
    return theta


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
    @fixed_blas_threads
    def from_hyperparameters(cls, x: np.ndarray, y: np.ndarray, hyper: GPHyperparameters) -> ExactGP:
        x, y, _ = _as_gp_data(x, y, None)
        n = len(x)
        ky = se_kernel(x, x, hyper.signal_variance, hyper.lengthscale) + hyper.noise_variance * np.eye(n)
        chol, jitter = cholesky_with_jitter(ky)
        alpha = scipy.linalg.cho_solve((chol, True), y)
        chol_inv = _triangular_inverse(chol)
        nll = 0.5 * np.sum(y * alpha) + y.shape[1] * np.sum(np.log(np.diag(chol))) + 0.5 * n * y.shape[1] * np.log(
            2 * np.pi)
        return cls(x, y, hyper, alpha, chol_inv, jitter, float(nll))

    @classmethod
    @fixed_blas_threads
    def fit(cls, x: np.ndarray, y: np.ndarray, ard: bool = False, max_iter: int = 200,
            init: GPHyperparameters | None = None, signal_variance: float | None = None) -> ExactGP:
        """Minimise eq. 10 over log hyper-parameters with L-BFGS-B (bounded), then factorise once.

        `signal_variance` fixes sigma_p^2 (the authors' code fixes sigma_p = 2, i.e. 4) and fits only the noise
        variance and the lengthscale(s); None fits all three (eq. 10 over omega = {sigma_n, sigma_p, l}).
        """
        x, y, _ = _as_gp_data(x, y, None)
        theta0, bounds, free = _fit_start(init or initial_hyperparameters(x, y, ard), signal_variance)

        def objective(t_free):
            theta = theta0.copy()
            theta[free] = t_free
            nll, grad = negative_log_marginal_likelihood(theta, x, y, ard, True)
            return nll, grad[free]

        theta = _minimize(objective, theta0, bounds, free, max_iter, "GP")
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


# ---------------------------------------------------------------------------------------------------
# Sparse GP: Titsias' collapsed variational bound (SGPR)
#
# Titsias (2009), "Variational learning of inducing variables in sparse Gaussian processes", AISTATS, eq. 9:
#   F = log N(y | 0, Qff + sn2 I) - tr(Kff - Qff) / (2 sn2),   Qff = Kfu Kuu^-1 Kuf,
# summed over the m output columns (one kernel shared by all action dimensions, as the exact GP does). F is a
# lower bound on the exact log marginal likelihood for any inducing inputs Z; with Z = X it equals it.
# With Luu = chol(Kuu), A A^T = Luu^-1 Kuf Kfu Luu^-T / sn2 and B = I + A A^T = LB LB^T (well conditioned):
#   log|Qff + sn2 I| = N log sn2 + log|B|,
#   y^T (Qff + sn2 I)^-1 y = y^T y / sn2 - ||c||^2,   c = LB^-1 Luu^-1 Kuf y / sn2,
#   tr(Qff) = sn2 tr(A A^T).
# With T = Luu^-1 Kuf (one triangular solve, M x N) the bound is a function of S = T T^T, Q = T y and y^T y
# only, whose gradient JAX takes in float64 on M x M matrices; the chain back through T costs one more M x N
# product (dF/dKuf = Luu^-T (2 dF/dS T + dF/dQ y^T)), and dF/dLuu = -dF/dKuf T^T needs only S and Q. Forming
# T rather than Kuf Kfu matters: tr(Kff - Qff) / sn2 cancels to a few digits, and Luu^-1 (Kuf Kfu) Luu^-T
# loses as many digits as Kuu's condition number has (measured: an objective noisy at 1e-6 relative, which
# stopped L-BFGS), T T^T only its square root.
# Predictions (Titsias eq. 6):
#   mean(s) = k_su Sigma^-1 Kuf y / sn2,  var(s) = sp2 - k_su (Kuu^-1 - Sigma^-1) k_us,  Sigma = Kuu + P / sn2,
# kept as alpha (M, m) and W (M, M) with W^T W = Kuu^-1 - Sigma^-1 = Luu^-T (I - B^-1) Luu^-1, so a query is
# the same two mat-vecs as the exact GP's (`ExactGP.alpha`, `ExactGP.chol_inv`) and the policy need not know
# which GP it has.

INIT_SUBSET = 1000  # states of the exact GP whose hyper-parameters start a sparse fit
SPARSE_JITTERS = (1e-6, 1e-5, 1e-4, 1e-3)  # relative to sp2, added to Kuu (raised during a fit only if needed)


def kmeans_inducing(x: np.ndarray, num_inducing: int, seed: int = 0, iters: int = 15,
                    block: int = 8192) -> np.ndarray:
    """`num_inducing` inducing inputs: k-means centres (Lloyd's algorithm, `iters` rounds) from a random subset.

    With `num_inducing >= len(x)` the inputs themselves (then SGPR is the exact GP)."""
    x = np.asarray(x, np.float64)
    if num_inducing >= len(x):
        return x.copy()
    rng = np.random.default_rng(seed)
    z = x[np.sort(rng.choice(len(x), num_inducing, replace=False))].copy()
    buf = np.empty((min(block, len(x)), len(z)))
    assign = np.empty(len(x), np.int64)
    for _ in range(iters):
        zz = np.sum(z * z, 1)
        for i in range(0, len(x), block):
            xb = x[i:i + block]
            d = buf[: len(xb)]
            np.matmul(xb, -2.0 * z.T, out=d)  # ||x - z||^2 - ||x||^2: enough for the argmin
            d += zz
            assign[i:i + len(xb)] = np.argmin(d, axis=1)
        counts = np.bincount(assign, minlength=len(z))
        sums = np.zeros_like(z)
        np.add.at(sums, assign, x)
        filled = counts > 0  # an empty cluster keeps its centre
        z[filled] = sums[filled] / counts[filled, None]
    return z


def _x64():
    import jax

    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # jax < 0.5

    return enable_x64()


_SMALL_BOUND = None


def _small_bound():
    """(-F, its gradient w.r.t. S, Q, log sn2, sp2) as a function of the M x M statistics (jitted once, float64),
    and the vector-Jacobian product of the Cholesky factorisation."""
    global _SMALL_BOUND
    if _SMALL_BOUND is None:
        import jax
        import jax.numpy as jnp
        from jax.scipy.linalg import solve_triangular

        def neg_bound(s, q, log_sn2, sp2, yy, n):
            sn2 = jnp.exp(log_sn2)
            m = q.shape[1]
            b = jnp.eye(s.shape[0]) + 0.5 * (s + s.T) / sn2
            lb = jnp.linalg.cholesky(b)
            c = solve_triangular(lb, q, lower=True) / sn2
            return 0.5 * (n * m * jnp.log(2 * jnp.pi) + m * n * log_sn2 + 2 * m * jnp.sum(jnp.log(jnp.diag(lb)))
                          + yy / sn2 - jnp.sum(c * c) + m * (n * sp2 - jnp.trace(s)) / sn2)

        def chol_vjp(kuu, g_l):
            return jax.vjp(jnp.linalg.cholesky, kuu)[1](jnp.tril(g_l))[0]

        _SMALL_BOUND = (jax.jit(jax.value_and_grad(neg_bound, argnums=(0, 1, 2, 3))), jax.jit(chol_vjp))
    return _SMALL_BOUND


def _kuu_with_jitter(z: np.ndarray, hp: GPHyperparameters) -> tuple[np.ndarray, np.ndarray, float]:
    kuu = se_kernel(z, z, hp.signal_variance, hp.lengthscale)
    for j in SPARSE_JITTERS:
        kj = kuu + (j * hp.signal_variance) * np.eye(len(z))
        try:
            scipy.linalg.cholesky(kj, lower=True)
            return kuu, kj, j * hp.signal_variance
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            continue
    raise GPError("the inducing points' kernel matrix is not positive definite even with jitter "
                  f"{SPARSE_JITTERS[-1]:g} x sp2; use fewer inducing points")


class _Workspace:
    """The (M, N) buffers of one fit, allocated once: a fresh 400 MB temporary per evaluation (M = 1000,
    N = 50k) cost about as much in page faults as the products themselves."""

    def __init__(self):
        self.shape = None

    def get(self, m: int, n: int) -> tuple[np.ndarray, ...]:
        if self.shape != (m, n):
            self.d, self.kuf, self.t, self.g = (np.empty((m, n)) for _ in range(4))
            self.shape = (m, n)
        return self.d, self.kuf, self.t, self.g


def sgpr_negative_bound(theta: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, ard: bool = False,
                        with_grad: bool = True, jitter: float | None = None, workspace: _Workspace | None = None):
    """-F (Titsias' collapsed bound, summed over the columns of y) and its gradient w.r.t. theta = log(sn2, sp2, l...).

    `jitter` (absolute, added to Kuu) is held fixed during a fit so the objective is smooth; None picks it.
    `workspace` keeps the (M, N) buffers between calls of one fit."""
    import jax.numpy as jnp
    from scipy.linalg.blas import dgemm, dtrsm

    hp = _unpack(theta, x.shape[1] if ard else None)
    n = len(x)
    if jitter is None:
        kuu, kuu_j, jitter = _kuu_with_jitter(z, hp)
    else:
        kuu = se_kernel(z, z, hp.signal_variance, hp.lengthscale)
        kuu_j = kuu + jitter * np.eye(len(z))
    d_uf, kuf, t, g_kuf = (workspace or _Workspace()).get(len(z), n)
    zs, xs = z / hp.lengthscale, x / hp.lengthscale
    np.matmul(zs, -2.0 * xs.T, out=d_uf)  # squared distances, in place
    d_uf += np.sum(zs * zs, 1)[:, None]
    d_uf += np.sum(xs * xs, 1)[None, :]
    np.maximum(d_uf, 0.0, out=d_uf)
    np.multiply(d_uf, -0.5, out=kuf)
    np.exp(kuf, out=kuf)
    kuf *= hp.signal_variance
    try:
        luu = scipy.linalg.cholesky(kuu_j, lower=True)
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
        raise GPError("the inducing points' kernel matrix is not positive definite at these hyper-parameters") from None
    # T = Luu^-1 Kuf in place: the C-ordered (M, N) buffer is the Fortran-ordered T^T, and T^T = Kuf^T Luu^-T
    np.copyto(t, kuf)
    dtrsm(1.0, luu, t.T, side=1, lower=1, trans_a=1, overwrite_b=1)
    s_mat = t @ t.T
    q = t @ y
    bound, chol_vjp = _small_bound()
    with _x64():
        val, grads = bound(jnp.asarray(s_mat), jnp.asarray(q), jnp.asarray(np.log(hp.noise_variance)),
                           jnp.asarray(hp.signal_variance), jnp.asarray(float(np.sum(y * y))), jnp.asarray(float(n)))
        val = float(val)
        if not np.isfinite(val):
            raise GPError("the sparse GP bound is not finite; check the inputs and hyper-parameters")
        if not with_grad:
            return val
        g_s, g_q, g_logsn2, g_sp2 = (np.asarray(g, np.float64) for g in grads)
        g_s = 0.5 * (g_s + g_s.T)
        lg = scipy.linalg.solve_triangular(luu, g_s, lower=True, trans="T")  # Luu^-T dF/dS
        lq = scipy.linalg.solve_triangular(luu, g_q, lower=True, trans="T")
        g_luu = -(2.0 * lg @ s_mat + lq @ q.T)
        g_kuu = np.asarray(chol_vjp(jnp.asarray(kuu_j), jnp.asarray(g_luu)), np.float64)
    # dF/dKuf = 2 Luu^-T dF/dS T + Luu^-T dF/dQ y^T, in place (as its transpose, Fortran-ordered)
    np.matmul(2.0 * lg, t, out=g_kuf)
    dgemm(1.0, y, lq, beta=1.0, c=g_kuf.T, trans_b=1, overwrite_c=1)
    g_kuu = 0.5 * (g_kuu + g_kuu.T)
    g_kuf *= kuf  # w_uf: d Kuf / d log sp2 = Kuf
    w_uf = g_kuf
    w_uu = g_kuu * kuu
    grad = np.empty_like(theta)
    grad[0] = float(g_logsn2)
    grad[1] = float(np.sum(w_uf) + np.sum(w_uu) + g_sp2 * hp.signal_variance)
    if ard:
        # sum_uf w_uf (z_uj - x_fj)^2 / l_j^2 for every j without forming the (M, N, d) differences
        wx, r_uf, c_uf = w_uf @ xs, w_uf.sum(1), w_uf.sum(0)
        wz, r_uu, c_uu = w_uu @ zs, w_uu.sum(1), w_uu.sum(0)
        grad[2:] = (r_uf @ zs**2 - 2.0 * np.sum(zs * wx, 0) + c_uf @ xs**2
                    + r_uu @ zs**2 - 2.0 * np.sum(zs * wz, 0) + c_uu @ zs**2)
    else:
        grad[2] = float(np.dot(w_uf.ravel(), d_uf.ravel()) + np.sum(w_uu * sq_dists(z, z, hp.lengthscale)))
    return float(val), grad


@dataclass
class SparseGP:
    """A fitted SGPR: inducing inputs and the predictive factors, used exactly like `ExactGP`.

    `x` holds the M inducing inputs (not the N training inputs); `alpha` and `chol_inv` play the roles they
    play in ExactGP (mean = k(s, x) alpha, latent variance = sp2 - ||chol_inv k(x, s)||^2)."""

    x: np.ndarray  # (M, d) inducing inputs
    hyper: GPHyperparameters
    alpha: np.ndarray  # (M, m)
    chol_inv: np.ndarray  # (M, M) W with W^T W = Kuu^-1 - Sigma^-1
    jitter: float
    nll: float  # -F at the fitted hyper-parameters: an upper bound on the exact NLL
    num_data: int

    @classmethod
    @fixed_blas_threads
    def from_data(cls, x: np.ndarray, y: np.ndarray, z: np.ndarray, hyper: GPHyperparameters,
                  jitter: float | None = None) -> SparseGP:
        """The SGPR posterior for inputs x, targets y, inducing inputs z and given hyper-parameters."""
        x, y, z = _as_gp_data(x, y, z)
        if jitter is None:
            _, kuu_j, jitter = _kuu_with_jitter(z, hyper)
        else:
            kuu_j = se_kernel(z, z, hyper.signal_variance, hyper.lengthscale) + jitter * np.eye(len(z))
        sn2 = hyper.noise_variance
        luu = scipy.linalg.cholesky(kuu_j, lower=True)
        kuf = se_kernel(z, x, hyper.signal_variance, hyper.lengthscale)
        luu_inv = _triangular_inverse(luu)
        a = luu_inv @ kuf  # (M, N) / sqrt(sn2) below
        b = np.eye(len(z)) + (a @ a.T) / sn2
        b = 0.5 * (b + b.T)
        lam, u = scipy.linalg.eigh(b)
        lam = np.maximum(lam, 1.0)  # B = I + A A^T has every eigenvalue >= 1
        # alpha = Sigma^-1 Kuf y / sn2 = Luu^-T B^-1 Luu^-1 Kuf y / sn2
        alpha = luu_inv.T @ (u @ ((u.T @ (a @ y)) / lam[:, None])) / sn2
        w = np.sqrt(1.0 - 1.0 / lam)[:, None] * (u.T @ luu_inv)
        theta = _pack(hyper)
        nll = sgpr_negative_bound(theta, x, y, z, ard=np.ndim(hyper.lengthscale) > 0, with_grad=False, jitter=jitter)
        return cls(z, hyper, alpha, w, float(jitter), float(nll), len(x))

    @classmethod
    def from_factors(cls, z, alpha, chol_inv, hyper: GPHyperparameters, jitter: float, nll: float,
                     num_data: int) -> SparseGP:
        """Rebuild a saved SGPR from its predictive factors (nothing to refactorise)."""
        return cls(np.asarray(z, np.float64), hyper, np.asarray(alpha, np.float64), np.asarray(chol_inv, np.float64),
                   float(jitter), float(nll), int(num_data))

    @classmethod
    @fixed_blas_threads
    def fit(cls, x: np.ndarray, y: np.ndarray, num_inducing: int, ard: bool = False, max_iter: int = 200,
            init: GPHyperparameters | None = None, signal_variance: float | None = None, seed: int = 0,
            z: np.ndarray | None = None) -> SparseGP:
        """Maximise the collapsed bound over log hyper-parameters (L-BFGS-B, the exact GP's bounds), with the
        inducing inputs fixed at k-means centres of x (or `z`); `signal_variance` holds sp2 fixed. Without
        `init`, the start is the exact GP fitted on a random INIT_SUBSET of the states (when there are more)."""
        x, y, _ = _as_gp_data(x, y, None)
        if num_inducing < 1:
            raise GPError(f"a sparse GP needs at least one inducing point, got {num_inducing}")
        _check_signal_variance(signal_variance)  # before the k-means, not after
        z = kmeans_inducing(x, num_inducing, seed) if z is None else np.asarray(z, np.float64)
        if init is None and len(x) > INIT_SUBSET:
            # start from the exact GP of a random subset (seconds): the bound then needs a few L-BFGS steps, each
            # of which costs about 2.5 M^2 N multiply-adds, instead of a few dozen from the median heuristic
            sub = np.sort(np.random.default_rng(seed).choice(len(x), INIT_SUBSET, replace=False))
            init = ExactGP.fit(x[sub], y[sub], ard=ard, max_iter=max_iter, signal_variance=signal_variance).hyper
        theta0, bounds, free = _fit_start(init or initial_hyperparameters(x, y, ard), signal_variance)
        # the jitter is fixed at what the initial hyper-parameters need, so the objective is smooth
        _, _, jitter = _kuu_with_jitter(z, _unpack(theta0, x.shape[1] if ard else None))
        workspace = _Workspace()

        def objective(t_free):
            # a trial step far out (a long lengthscale makes Kuu nearly singular) may need more jitter: raise it
            # for the rest of the fit rather than hand L-BFGS-B a non-finite value it cannot back off from
            nonlocal jitter
            theta = theta0.copy()
            theta[free] = t_free
            while True:
                try:
                    val, grad = sgpr_negative_bound(theta, x, y, z, ard, True, jitter, workspace)
                    return val, grad[free]
                except GPError:
                    sp2 = float(np.exp(theta[1]))
                    if jitter >= SPARSE_JITTERS[-1] * sp2:
                        raise
                    jitter = next(j * sp2 for j in SPARSE_JITTERS if j * sp2 > jitter)

        theta = _minimize(objective, theta0, bounds, free, max_iter, "sparse GP")
        return cls.from_data(x, y, z, _unpack(theta, x.shape[1] if ard else None), jitter)

    def predict(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """xs (k, d) -> mean (k, m), latent variance (k,)."""
        xs = np.asarray(xs, np.float64)
        ks = se_kernel(xs, self.x, self.hyper.signal_variance, self.hyper.lengthscale)
        v = ks @ self.chol_inv.T
        return ks @ self.alpha, np.maximum(self.hyper.signal_variance - np.sum(v * v, axis=1), 0.0)


def _as_gp_data(x, y, z):
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if y.ndim == 1:
        y = y[:, None]
    _check_inputs(x, y)
    if z is not None:
        z = np.asarray(z, np.float64)
        if z.ndim != 2 or z.shape[1] != x.shape[1] or not np.all(np.isfinite(z)):
            raise GPError(f"inducing inputs must be finite with shape (M, {x.shape[1]}), got {z.shape}")
    return x, y, z
