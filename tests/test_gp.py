import numpy as np
import pytest

from gpdp.gp import (
    ExactGP,
    GPError,
    GPHyperparameters,
    cholesky_with_jitter,
    negative_log_marginal_likelihood,
    se_kernel,
)


def _reference_posterior(x, y, xs, hp):
    k = se_kernel(x, x, hp.signal_variance, hp.lengthscale) + hp.noise_variance * np.eye(len(x))
    ks = se_kernel(xs, x, hp.signal_variance, hp.lengthscale)
    mean = ks @ np.linalg.solve(k, y)
    cov = se_kernel(xs, xs, hp.signal_variance, hp.lengthscale) - ks @ np.linalg.solve(k, ks.T)
    return mean, np.diag(cov)


def test_kernel_by_hand():
    x1 = np.array([[0.0, 0.0]])
    x2 = np.array([[1.0, 2.0]])
    assert se_kernel(x1, x2, 2.0, 1.5)[0, 0] == pytest.approx(2.0 * np.exp(-5.0 / (2 * 1.5**2)))


def test_posterior_matches_numpy_solve():
    rng = np.random.default_rng(0)
    x, y, xs = rng.normal(size=(20, 3)), rng.normal(size=(20, 2)), rng.normal(size=(7, 3))
    hp = GPHyperparameters(0.05, 1.3, 0.8)
    gp = ExactGP.from_hyperparameters(x, y, hp)
    mean, var = gp.predict(xs)
    ref_mean, ref_var = _reference_posterior(x, y, xs, hp)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(var, ref_var, rtol=1e-8, atol=1e-10)
    # the NLL at these hyper-parameters equals eq. 10 computed directly, per output column
    k = se_kernel(x, x, 1.3, 0.8) + 0.05 * np.eye(20)
    ref_nll = sum(0.5 * y[:, j] @ np.linalg.solve(k, y[:, j]) + 0.5 * np.linalg.slogdet(k)[1]
                  + 10 * np.log(2 * np.pi) for j in range(2))
    assert gp.nll == pytest.approx(ref_nll, rel=1e-10)


@pytest.mark.parametrize("ard", [False, True])
def test_nll_gradient_matches_finite_differences(ard):
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(15, 3)), rng.normal(size=(15, 2))
    theta = np.log([0.1, 0.9] + ([0.7, 1.2, 2.0] if ard else [1.1]))
    _, grad = negative_log_marginal_likelihood(theta, x, y, ard)
    eps = 1e-6
    fd = np.array([(negative_log_marginal_likelihood(theta + eps * e, x, y, ard, with_grad=False)
                    - negative_log_marginal_likelihood(theta - eps * e, x, y, ard, with_grad=False)) / (2 * eps)
                   for e in np.eye(len(theta))])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)


def test_fit_recovers_known_hyperparameters_and_predicts_held_out():
    rng = np.random.default_rng(2)
    true = GPHyperparameters(noise_variance=0.01, signal_variance=1.0, lengthscale=1.5)
    x = rng.uniform(-5, 5, size=(500, 2))
    k = se_kernel(x, x, true.signal_variance, true.lengthscale) + 1e-9 * np.eye(500)
    f = np.linalg.cholesky(k) @ rng.normal(size=(500, 3))
    y = f + rng.normal(scale=0.1, size=f.shape)
    train, test = slice(0, 400), slice(400, 500)
    gp = ExactGP.fit(x[train], y[train])
    hp = gp.hyper
    # stated tolerances: lengthscale within 20 %, signal variance within a factor 2, noise within 40 %
    assert hp.lengthscale == pytest.approx(1.5, rel=0.2)
    assert 0.5 < hp.signal_variance < 2.0
    assert hp.noise_variance == pytest.approx(0.01, rel=0.4)
    mean, _ = gp.predict(x[test])
    rmse = float(np.sqrt(np.mean((mean - f[test]) ** 2)))
    assert rmse < 0.1  # held-out error against the noiseless function, below the noise level
    # a fit beats the initial guess's likelihood
    assert gp.nll < ExactGP.from_hyperparameters(x[train], y[train], GPHyperparameters(0.5, 0.2, 5.0)).nll


def test_ard_finds_irrelevant_dimension():
    rng = np.random.default_rng(3)
    x = rng.uniform(-3, 3, size=(200, 2))
    y = np.sin(x[:, :1]) + 0.05 * rng.normal(size=(200, 1))
    gp = ExactGP.fit(x, y, ard=True)
    assert gp.hyper.lengthscale[1] > 5 * gp.hyper.lengthscale[0]


def test_jitter_escalation_and_clear_failure():
    x = np.zeros((5, 2))  # five identical inputs: singular without noise
    k = se_kernel(x, x, 1.0, 1.0)
    chol, jitter = cholesky_with_jitter(k)
    assert jitter > 0 and np.all(np.isfinite(chol))
    bad = -np.eye(3)
    with pytest.raises(GPError, match="not positive definite even with jitter"):
        cholesky_with_jitter(bad)
    with pytest.raises(GPError, match="NaN or infinite"):
        ExactGP.fit(np.array([[np.nan, 0.0]]), np.zeros((1, 1)))


def test_fixed_signal_variance_is_held_and_the_rest_fitted():
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, (200, 1))
    y = np.sin(x) + 0.05 * rng.normal(size=x.shape)
    fitted = ExactGP.fit(x, y)
    fixed = ExactGP.fit(x, y, signal_variance=4.0)
    assert fixed.hyper.signal_variance == 4.0 and fitted.hyper.signal_variance != pytest.approx(4.0, rel=0.1)
    # the held sigma_p^2 is the far-field variance; the lengthscale and noise are still fitted to the data
    assert fixed.predict(np.array([[50.0]]))[1][0] == pytest.approx(4.0, rel=1e-6)
    xs = np.linspace(-2.5, 2.5, 50)[:, None]
    assert np.max(np.abs(fixed.predict(xs)[0] - np.sin(xs))) < 0.1
    assert fixed.nll >= fitted.nll - 1e-6  # the constrained optimum cannot beat the free one
    with pytest.raises(GPError, match="positive"):
        ExactGP.fit(x, y, signal_variance=-1.0)


# --- sparse GP (SGPR) ---------------------------------------------------------------------------------

def _sgpr_data(n=200, d=4, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    y = np.stack([np.sin(x[:, 0]) + 0.1 * rng.normal(size=n), np.cos(x[:, 1]) * x[:, 2]], 1)
    return x, y


@pytest.mark.parametrize("ard", [False, True])
def test_sgpr_gradient_matches_finite_differences(ard):
    from gpdp.gp import kmeans_inducing, sgpr_negative_bound

    x, y = _sgpr_data()
    z = kmeans_inducing(x, 30, seed=0)
    theta = np.concatenate([[np.log(0.05), np.log(1.3)], np.log([1.1, 0.9, 1.4, 2.0] if ard else [1.2])])
    _, grad = sgpr_negative_bound(theta, x, y, z, ard, True, jitter=1e-6)
    h = 1e-5
    fd = [(sgpr_negative_bound(theta + e, x, y, z, ard, False, jitter=1e-6)
           - sgpr_negative_bound(theta - e, x, y, z, ard, False, jitter=1e-6)) / (2 * h)
          for e in np.eye(len(theta)) * h]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("ard", [False, True])
def test_sgpr_with_every_point_inducing_is_the_exact_gp(ard):
    from gpdp.gp import SparseGP

    x, y = _sgpr_data()
    hp = GPHyperparameters(0.05, 1.3, np.array([1.1, 0.9, 1.4, 2.0]) if ard else 1.2)
    sparse = SparseGP.from_data(x, y, x, hp, jitter=1e-10)
    exact = ExactGP.from_hyperparameters(x, y, hp)
    xs = np.random.default_rng(1).normal(size=(50, 4))
    (ms, vs), (me, ve) = sparse.predict(xs), exact.predict(xs)
    np.testing.assert_allclose(ms, me, atol=1e-6)
    np.testing.assert_allclose(vs, ve, atol=1e-6)
    assert sparse.nll == pytest.approx(exact.nll, rel=1e-7)


@pytest.mark.parametrize("m", [5, 20, 80])
def test_sgpr_bound_is_below_the_exact_marginal_likelihood(m):
    from gpdp.gp import SparseGP, kmeans_inducing, negative_log_marginal_likelihood, sgpr_negative_bound

    x, y = _sgpr_data()
    z = kmeans_inducing(x, m, seed=0)
    for theta in (np.log([0.05, 1.3, 1.2]), np.log([0.01, 4.0, 3.0]), np.log([0.3, 0.5, 0.5])):
        bound = sgpr_negative_bound(theta, x, y, z, False, False, jitter=1e-8)
        exact = negative_log_marginal_likelihood(theta, x, y, False, False)
        assert bound > exact  # -F >= -log p(y): F is a lower bound
    fitted = SparseGP.fit(x, y, m)
    assert fitted.nll > ExactGP.fit(x, y).nll and fitted.num_data == 200 and fitted.x.shape == (m, 4)


def test_sgpr_bound_tightens_with_more_inducing_points_and_holds_a_fixed_signal_variance():
    from gpdp.gp import SparseGP

    x, y = _sgpr_data()
    nlls = [SparseGP.fit(x, y, m).nll for m in (5, 20, 80)]
    assert nlls[0] > nlls[1] > nlls[2] > ExactGP.fit(x, y).nll
    held = SparseGP.fit(x, y, 20, signal_variance=4.0)
    assert held.hyper.signal_variance == 4.0
    with pytest.raises(GPError, match="at least one inducing point"):
        SparseGP.fit(x, y, 0)


def test_kmeans_inducing_is_seeded_and_inside_the_data():
    from gpdp.gp import kmeans_inducing

    x, _ = _sgpr_data()
    a, b = kmeans_inducing(x, 16, seed=3), kmeans_inducing(x, 16, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, kmeans_inducing(x, 16, seed=4))
    assert np.all(a.min(0) >= x.min(0)) and np.all(a.max(0) <= x.max(0))
    np.testing.assert_array_equal(kmeans_inducing(x, 500), x)


def test_fit_and_factorisation_do_not_depend_on_the_processes_blas_threads():
    """A sweep worker pinned to one core runs OpenBLAS on one thread, a plain process on every core; the GP must
    come out bit-identical in both (it once differed in hundreds of float32 posterior entries, enough to move an
    agent's return by 5 %)."""
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from gpdp.gp import ExactGP\n"
            "rng = np.random.default_rng(0)\n"
            "x = rng.normal(size=(600, 17))\n"
            "y = np.tanh(x[:, :6] + 0.3 * x[:, 6:12]) + 0.05 * rng.normal(size=(600, 6))\n"
            "gp = ExactGP.fit(x, y, signal_variance=4.0, max_iter=30)\n"
            "print(float(gp.hyper.noise_variance).hex(), float(np.asarray(gp.hyper.lengthscale)).hex(),"
            " gp.alpha.sum().hex(), gp.chol_inv.sum().hex())\n")
    import os

    out = {n: subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**os.environ, "OPENBLAS_NUM_THREADS": str(n), "OMP_NUM_THREADS": str(n),
                                  "MKL_NUM_THREADS": str(n)}).stdout
           for n in (1, 2, 4)}
    assert out[1] == out[2] == out[4] and out[1].count("0x") == 4



@pytest.mark.skipif(not hasattr(__import__("os"), "sched_setaffinity"), reason="needs sched_setaffinity (Linux)")
def test_the_short_blas_wait_fits_the_same_gp_and_a_users_setting_wins():
    """On one core the GP's second BLAS thread spun after every call (a 1000-point fit 27x slower; gpdp/blas.py).
    A process that has not loaded NumPy sets OPENBLAS_THREAD_TIMEOUT, as every `gpdp` command does, a user's
    value wins, and the GP fitted with the short wait, here on one core, is bit for bit the one fitted with
    OpenBLAS's default spinning."""
    import os
    import subprocess
    import sys

    code = ("import os, sys\n"
            "os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})\n"
            "from gpdp.blas import prefer_short_blas_wait\n"
            "set_here = prefer_short_blas_wait() if sys.argv[1] == 'prefer' else None\n"
            "import numpy as np\n"
            "from gpdp.gp import ExactGP\n"
            "again = prefer_short_blas_wait()\n"
            "rng = np.random.default_rng(0)\n"
            "x = rng.normal(size=(150, 17))\n"
            "y = np.tanh(x[:, :6] + 0.3 * x[:, 6:12]) + 0.05 * rng.normal(size=(150, 6))\n"
            "gp = ExactGP.fit(x, y, max_iter=30)\n"
            "print(set_here, again, os.environ.get('OPENBLAS_THREAD_TIMEOUT'), float(gp.hyper.noise_variance).hex(),"
            " gp.alpha.sum().hex(), gp.chol_inv.sum().hex(), float(np.abs(gp.chol_inv).sum()).hex())\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}

    def run(mode, **extra):
        proc = subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True,
                              env={**env, **extra})
        assert proc.returncode == 0, proc.stderr
        return proc.stdout.split()

    short, spinning, users = run("prefer"), run("default"), run("prefer", OPENBLAS_THREAD_TIMEOUT="12")
    # after NumPy has loaded, the setting could no longer act, and is not made
    assert short[:3] == ["True", "False", "4"] and spinning[:3] == ["None", "False", "None"]
    assert users[:3] == ["False", "False", "12"]
    assert short[3:] == spinning[3:] == users[3:] and len(short) == 7


def test_every_gpdp_command_sets_the_short_blas_wait():
    import subprocess
    import sys

    code = ("import os, sys\n"
            "from gpdp.cli import main\n"
            "assert 'numpy' not in sys.modules and 'OPENBLAS_THREAD_TIMEOUT' not in os.environ\n"
            "main(['info', '/nonexistent'])\n"
            "print(os.environ.get('OPENBLAS_THREAD_TIMEOUT'))\n")
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0 and proc.stdout.split() == ["4"], proc.stdout + proc.stderr
