import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpdp.diffusion import make_schedule, q_sample, reverse_mean, sample
from gpdp.nets import mish


def test_vp_schedule_matches_closed_form():
    n, bmin, bmax = 5, 0.1, 10.0
    s = make_schedule("vp", n, bmin, bmax)
    alphas = [np.exp(-bmin / n - 0.5 * (bmax - bmin) * (2 * i - 1) / n**2) for i in range(1, n + 1)]
    np.testing.assert_allclose(np.asarray(s.alphas), alphas, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.betas), 1 - np.array(alphas), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.alpha_bars), np.cumprod(alphas), rtol=1e-6)
    assert 0.19 < float(s.betas[0]) < 0.2 and 0.83 < float(s.betas[-1]) < 0.84  # docs/protocol.md: 0.2 .. 0.84


def test_other_schedules_and_bad_name():
    for name in ("linear", "cosine"):
        s = make_schedule(name, 10)
        assert np.all(np.diff(np.asarray(s.alpha_bars)) < 0) and np.all(np.asarray(s.betas) > 0)
    with pytest.raises(ValueError, match="unknown schedule 'foo'; choose one of vp, linear, cosine"):
        make_schedule("foo", 5)


def test_mish_single_exponential_matches_definition():
    x = jnp.linspace(-30, 30, 2001)
    ref = np.asarray(x, np.float64) * np.tanh(np.log1p(np.exp(np.asarray(x, np.float64))))
    np.testing.assert_allclose(np.asarray(mish(x)), ref, rtol=1e-5, atol=1e-6)
    g = jax.grad(lambda v: mish(v).sum())(x)
    ref_g = jax.grad(lambda v: (v * jnp.tanh(jax.nn.softplus(v))).sum())(x)
    np.testing.assert_allclose(np.asarray(g), np.asarray(ref_g), rtol=1e-4, atol=1e-5)


def test_reverse_mean_inverts_noising_with_the_true_noise():
    # with eps_theta = the true eps, mu_theta at step 1 (index 0) recovers a0 exactly: alpha_bar_1 = alpha_1
    s = make_schedule("vp", 5)
    a0 = jnp.array([[0.3, -0.5]])
    eps = jnp.array([[0.7, 0.1]])
    a1 = q_sample(s, a0, jnp.array([0]), eps)
    np.testing.assert_allclose(np.asarray(reverse_mean(s, a1, 0, eps)), np.asarray(a0), rtol=1e-5)


def test_sampler_shapes_clip_noise_and_guidance_hook():
    s = make_schedule("vp", 5)
    obs = jnp.zeros((4, 3))
    zero = lambda o, a, t: jnp.zeros_like(a)
    a = sample(zero, s, obs, jax.random.PRNGKey(0), 2)
    assert a.shape == (4, 2) and np.all(np.abs(np.asarray(a)) <= 1.0)
    steps_seen = []

    def guide(mu, step):
        steps_seen.append(step)
        return 5.0 - mu  # pull hard toward 5 at every step

    g = sample(zero, s, obs, jax.random.PRNGKey(0), 2, guidance=guide, clip=False, guide_last_step=True)
    assert steps_seen == [4, 3, 2, 1, 0]
    np.testing.assert_allclose(np.asarray(g), 5.0, atol=1e-5)  # last step has no noise


def test_noise_free_last_step_is_not_guided_by_default():
    """Eq. 6 scales the shift by the step's covariance, zero on the last step: by default the final action is the
    denoiser's mean of the guided a^1, not the guidance target; --guide-last-step puts it on the target."""
    s = make_schedule("vp", 5)
    obs = jnp.zeros((4, 3))
    eps = lambda o, a, t: 0.3 * jnp.ones_like(a)  # a denoiser that moves every sample
    steps_seen = []

    def guide(mu, step):
        steps_seen.append(step)
        return 0.5 - mu  # weight 1 toward the constant c = 0.5

    key = jax.random.PRNGKey(1)
    default = np.asarray(sample(eps, s, obs, key, 2, guidance=guide, clip=False))
    assert steps_seen == [4, 3, 2, 1]
    # replay: a^1 = c + sqrt(beta_2) z_2 (step 2 landed on c, then its noise), then one unguided mean
    k0, k = jax.random.split(key)
    noises = jax.random.normal(k, (5, 4, 2))
    a1 = 0.5 + np.sqrt(float(s.betas[1])) * np.asarray(noises[1])
    expected = np.asarray(reverse_mean(s, jnp.asarray(a1), 0, 0.3 * jnp.ones((4, 2))))
    np.testing.assert_allclose(default, expected, rtol=1e-5, atol=1e-6)
    assert np.abs(default - 0.5).min() > 1e-3
    guided_last = np.asarray(sample(eps, s, obs, key, 2, guidance=guide, clip=False, guide_last_step=True))
    np.testing.assert_allclose(guided_last, 0.5, atol=1e-6)


def test_clip_each_step_keeps_every_guided_mean_in_the_box():
    s = make_schedule("vp", 5)
    obs = jnp.zeros((3, 2))
    zero = lambda o, a, t: jnp.zeros_like(a)

    def guide(mu, step):
        return 4.0 - mu  # target far outside [-1, 1]

    a = np.asarray(sample(zero, s, obs, jax.random.PRNGKey(0), 2, guidance=guide, clip=False, clip_each_step=True,
                          guide_last_step=True))
    np.testing.assert_allclose(a, 1.0, atol=1e-6)  # clipped at the last guided mean, not 4
    b = np.asarray(sample(zero, s, obs, jax.random.PRNGKey(0), 2, guidance=guide, clip=False, guide_last_step=True))
    np.testing.assert_allclose(b, 4.0, atol=1e-5)


def test_step_variances_closed_form():
    from gpdp.diffusion import step_variances

    s = make_schedule("vp", 5)
    b, ab = np.asarray(s.betas, np.float64), np.asarray(s.alpha_bars, np.float64)
    np.testing.assert_allclose(np.asarray(step_variances(s, "beta")), b, rtol=1e-6)
    post = np.asarray(step_variances(s, "posterior"))
    np.testing.assert_allclose(post[1:], b[1:] * (1 - ab[:-1]) / (1 - ab[1:]), rtol=1e-5)
    assert post[0] == pytest.approx(0.0, abs=1e-7) and np.all(post[1:] < b[1:])
    with pytest.raises(ValueError, match="unknown sampler variance"):
        step_variances(s, "ddim")


def test_sampler_spread_matches_the_linear_gaussian_recursion():
    """Data a0 ~ N(0, sd^2) has the exact noise predictor E[eps | a_i] = sqrt(1 - ab) a_i / (ab sd^2 + 1 - ab),
    so every reverse step is linear, a_{i-1} = c_i a_i + sigma_i z, and the output variance follows
    Var_{i-1} = c_i^2 Var_i + sigma_i^2 from Var_N = 1. The sampler must match that reference for both noise
    choices; the posterior variance gives the narrower (lower-temperature) policy."""
    from gpdp.diffusion import step_variances

    s = make_schedule("vp", 5)
    sd = 0.3
    b, al, ab = (np.asarray(x, np.float64) for x in (s.betas, s.alphas, s.alpha_bars))

    def exact_eps(obs, a, step):
        abar = s.alpha_bars[step][:, None]
        return jnp.sqrt(1 - abar) * a / (abar * sd**2 + 1 - abar)

    obs = jnp.zeros((40_000, 1))
    got = {}
    for v in ("beta", "posterior"):
        sig2 = np.asarray(step_variances(s, v), np.float64)
        var = 1.0
        for i in range(4, -1, -1):
            c = (1 - b[i] / (ab[i] * sd**2 + 1 - ab[i])) / np.sqrt(al[i])
            var = c**2 * var + (sig2[i] if i > 0 else 0.0)
        a = np.asarray(sample(exact_eps, s, obs, jax.random.PRNGKey(0), 1, clip=False, variance=v))
        got[v] = float(np.std(a))
        assert got[v] == pytest.approx(np.sqrt(var), rel=0.03), v
    assert got["posterior"] < 0.8 * got["beta"]
