"""Diffusion policy pieces: noise schedules, forward noising, the epsilon loss and the reverse sampler.

Indexing: the paper's step i = 1..N is index i - 1 here; arrays `betas`, `alphas`, `alpha_bars` have
shape (N,). The reverse sampler starts at a^N ~ N(0, I) and applies, for i = N..1 (paper eqs. 2-3),

    mu_theta = (a^i - beta_i / sqrt(1 - alpha_bar_i) * eps_theta(s, a^i, i)) / sqrt(alpha_i)
    a^{i-1}  = mu_theta + guidance_i(mu_theta) + sqrt(beta_i) z,   z ~ N(0, I), no noise at i = 1,

with Sigma_theta = beta_i I, and clips the final action to [-1, 1].

Guidance (eq. 6) shifts a step's mean by Sigma Sigma_omega^-1 (mu_omega - mu_theta), where Sigma is the
covariance of the Gaussian that step samples from. The last step (i = 1) samples nothing: it returns its
mean, so its covariance, and with it its guidance, is zero. By default it is therefore not guided (the GPDP
authors' code does the same, Sigma_dp = 0 on that step); `guide_last_step=True` guides it with beta_1, the
reading that pulls the final action onto the GP mean (weight 0.94-0.96 near the data) and cost our
Walker2d agent three quarters of its return (results/walker2d-v5-hours/ablation.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from gpdp.errors import GPDPError
from gpdp.kernels import dot_general_for
from gpdp.nets import activation, sinusoidal_embedding

SCHEDULES = ("vp", "linear", "cosine")


class Schedule(NamedTuple):
    betas: jax.Array  # (N,)
    alphas: jax.Array  # (N,) 1 - beta_i
    alpha_bars: jax.Array  # (N,) prod_{j <= i} alpha_j

    @property
    def num_steps(self) -> int:
        return self.betas.shape[0]


def vp_betas(num_steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> np.ndarray:
    """Discretised VP-SDE (Song et al. 2021; as used by Diffusion-QL):
    alpha_i = exp(-beta_min / N - 0.5 (beta_max - beta_min) (2i - 1) / N^2), beta_i = 1 - alpha_i."""
    i = np.arange(1, num_steps + 1, dtype=np.float64)
    n = float(num_steps)
    alphas = np.exp(-beta_min / n - 0.5 * (beta_max - beta_min) * (2 * i - 1) / n**2)
    return 1.0 - alphas


def linear_betas(num_steps: int, beta_start: float = 1e-4, beta_end: float = 2e-2) -> np.ndarray:
    """DDPM's linear schedule (Ho et al. 2020)."""
    return np.linspace(beta_start, beta_end, num_steps, dtype=np.float64)


def cosine_betas(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    """Improved-DDPM cosine schedule (Nichol & Dhariwal 2021)."""
    t = np.linspace(0, num_steps, num_steps + 1, dtype=np.float64) / num_steps
    f = np.cos((t + s) / (1 + s) * np.pi / 2) ** 2
    return np.clip(1 - f[1:] / f[:-1], 0, max_beta)


def make_schedule(name: str, num_steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> Schedule:
    if num_steps < 1:
        raise ValueError("num_diffusion_steps must be >= 1")
    if name == "vp":
        betas = vp_betas(num_steps, beta_min, beta_max)
    elif name == "linear":
        betas = linear_betas(num_steps)
    elif name == "cosine":
        betas = cosine_betas(num_steps)
    else:
        raise ValueError(f"unknown schedule {name!r}; choose one of {', '.join(SCHEDULES)}")
    alphas = 1.0 - betas
    return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(alphas, jnp.float32),
                    jnp.asarray(np.cumprod(alphas), jnp.float32))


class NoiseNet(nn.Module):
    """eps_theta(s, a^i, i): MLP on [state, noisy action, step embedding] (Diffusion-QL's layout).

    obs: (batch, obs_dim), noisy_action: (batch, action_dim), step: (batch,) int index 0..N-1.
    """

    action_dim: int
    hidden: tuple[int, ...] = (256, 256, 256)
    activation: str = "mish"
    time_embed_dim: int = 16
    precision: str = "float32"
    """Matmul precision of the main MLP (gpdp.nets.MLP.precision); the small step-embedding layers stay float32."""

    @nn.compact
    def __call__(self, obs, noisy_action, step):
        act = activation(self.activation)
        dot = dot_general_for(self.precision)
        t = sinusoidal_embedding(step + 1, self.time_embed_dim)
        t = nn.Dense(self.time_embed_dim)(act(nn.Dense(2 * self.time_embed_dim)(t)))
        x = jnp.concatenate([obs, noisy_action, t], axis=-1)
        for w in self.hidden:
            x = act(nn.Dense(w, dot_general=dot)(x))
        return nn.Dense(self.action_dim, dot_general=dot)(x)


EpsFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # (obs, a_i, step) -> eps


def q_sample(schedule: Schedule, actions: jax.Array, step: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward noising: sqrt(alpha_bar_i) a + sqrt(1 - alpha_bar_i) eps (argument of eq. 4)."""
    ab = schedule.alpha_bars[step][:, None]
    return jnp.sqrt(ab) * actions + jnp.sqrt(1.0 - ab) * noise


def epsilon_loss(eps_fn: EpsFn, schedule: Schedule, obs: jax.Array, actions: jax.Array, key) -> jax.Array:
    """Paper eq. 4: E ||eps - eps_theta(s, sqrt(ab_i) a + sqrt(1 - ab_i) eps, i)||^2, i ~ U{1..N}.

    Averaged over the batch and the action dimensions (the usual MSE scaling)."""
    k_step, k_noise = jax.random.split(key)
    step = jax.random.randint(k_step, (actions.shape[0],), 0, schedule.num_steps)
    noise = jax.random.normal(k_noise, actions.shape)
    pred = eps_fn(obs, q_sample(schedule, actions, step, noise), step)
    return jnp.mean((pred - noise) ** 2)


def reverse_mean(schedule: Schedule, a_i: jax.Array, step: jax.Array | int, eps: jax.Array) -> jax.Array:
    """mu_theta(s, a^i, i) of paper eq. 3."""
    beta = schedule.betas[step]
    return (a_i - beta / jnp.sqrt(1.0 - schedule.alpha_bars[step]) * eps) / jnp.sqrt(schedule.alphas[step])


GuidanceFn = Callable[[jax.Array, jax.Array], jax.Array]  # (mu_theta (batch, d), step) -> shift of the mean


SAMPLER_VARIANCES = ("beta", "posterior")


def check_sampler_variance(variance: str) -> str:
    """`variance` if it names a SAMPLER_VARIANCES entry, else a GPDPError (for policies and the CLI)."""
    if variance not in SAMPLER_VARIANCES:
        raise GPDPError(f"unknown sampler variance {variance!r}; choose one of {', '.join(SAMPLER_VARIANCES)}")
    return variance


def step_variances(schedule: Schedule, variance: str = "beta") -> jax.Array:
    """Variance of the noise added by reverse step i (index i - 1), (N,); index 0 adds none.

    beta: Sigma_theta = beta_i I (paper eqs. 2-3, docs/protocol.md). posterior: DDPM's posterior variance
    beta_i (1 - alpha_bar_{i-1}) / (1 - alpha_bar_i) (Ho et al. 2020, what the Diffusion-QL code samples
    with). The two agree as N grows; at N = 5 the posterior one is much smaller (0.16 vs 0.46 at i = 2).
    """
    if variance == "beta":
        return schedule.betas
    if variance == "posterior":
        ab_prev = jnp.concatenate([jnp.ones((1,)), schedule.alpha_bars[:-1]])
        return schedule.betas * (1.0 - ab_prev) / (1.0 - schedule.alpha_bars)
    raise ValueError(f"unknown sampler variance {variance!r}; choose one of {', '.join(SAMPLER_VARIANCES)}")


def sample(eps_fn: EpsFn, schedule: Schedule, obs: jax.Array, key, action_dim: int,
           guidance: GuidanceFn | None = None, clip: bool = True, variance: str = "beta",
           guide_last_step: bool = False, clip_each_step: bool = False) -> jax.Array:
    """Batched reverse process (paper eqs. 2-3, guided by eq. 5-6 when `guidance` is given).

    obs: (batch, obs_dim) -> actions (batch, action_dim). `key`: one PRNG key for the batch (training), or a
    (batch, 2) array of raw keys, one per row (acting: gpdp.rows). Differentiable (Diffusion-QL needs the gradient
    of Q(s, a) through the whole chain). `guidance(mu, step)` returns Sigma g for that step; it is called for
    the noisy steps i = N..2 only, and for the noise-free last step too when `guide_last_step`.
    `variance` picks the noise added per step (`step_variances`). `clip_each_step` clips every guided mean
    to [-1, 1] before its noise is added (the GPDP authors' sampler).
    """
    sigmas = jnp.sqrt(step_variances(schedule, variance))
    n = schedule.num_steps
    if jnp.ndim(key) == 2:  # (batch, 2): one raw key per row, so a row's draws do not depend on the batch
        def draws(k):
            k0, k1 = jax.random.split(k)
            return jax.random.normal(k0, (action_dim,)), jax.random.normal(k1, (n, action_dim))

        a, noises = jax.vmap(draws)(key)
        noises = jnp.swapaxes(noises, 0, 1)
    else:
        k0, key = jax.random.split(key)
        a = jax.random.normal(k0, (obs.shape[0], action_dim))
        noises = jax.random.normal(key, (n, obs.shape[0], action_dim))

    for step in range(n - 1, -1, -1):  # unrolled: N is small (5) and each step has its own constants
        steps = jnp.full((obs.shape[0],), step, jnp.int32)
        mu = reverse_mean(schedule, a, step, eps_fn(obs, a, steps))
        if guidance is not None and (step > 0 or guide_last_step):
            mu = mu + guidance(mu, step)
            if clip_each_step:
                mu = jnp.clip(mu, -1.0, 1.0)
        a = mu + (sigmas[step] * noises[step] if step > 0 else 0.0)
    return jnp.clip(a, -1.0, 1.0) if clip else a
