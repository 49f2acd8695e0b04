"""Network building blocks (no algorithm logic): MLP, Mish, sinusoidal step embedding, ensembles."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


@jax.custom_jvp
def mish(x: jax.Array) -> jax.Array:
    """Mish (Misra 2019), x tanh(softplus(x)), with a single exponential.

    With e = exp(x): tanh(log(1 + e)) = ((1 + e)^2 - 1) / ((1 + e)^2 + 1) = n / (n + 2), n = e (e + 2).
    For x > 20 the ratio is 1 to float32 precision, so x is returned there (and exp cannot overflow).
    The derivative (below) reuses the same exponential instead of differentiating through it.
    """
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    return jnp.where(x > 20.0, x, x * n / (n + 2.0))


@mish.defjvp
def _mish_jvp(primals, tangents):
    # d/dx x tanh(sp(x)) = t + x (1 - t^2) sigmoid(x), t = tanh(softplus(x)) = n / (n + 2). With r = 1 / (n + 2):
    # 1 - t^2 = 4 (n + 1) r^2 = 4 (1 + e)^2 r^2 and sigmoid(x) = e / (1 + e), so the derivative is
    # t + 4 x e (1 + e) r^2: one division for value and derivative together.
    (x,), (dx,) = primals, tangents
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    r = 1.0 / (n + 2.0)
    t = n * r
    big = x > 20.0
    y = jnp.where(big, x, x * t)
    grad = jnp.where(big, 1.0, t + 4.0 * x * e * (1.0 + e) * r * r)
    return y, grad * dx


ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "mish": mish,
    "relu": nn.relu,
    "tanh": jnp.tanh,
    "gelu": nn.gelu,
    "silu": nn.silu,
}


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {', '.join(ACTIVATIONS)}") from None


class MLP(nn.Module):
    """x: (..., in_dim) -> (..., out_dim); `hidden` layers with the named activation."""

    hidden: Sequence[int]
    out_dim: int
    activation: str = "relu"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = activation(self.activation)
        for width in self.hidden:
            x = act(nn.Dense(width)(x))
        return nn.Dense(self.out_dim)(x)


class QEnsemble(nn.Module):
    """`num` independent Q networks on (obs, action): returns (num, batch)."""

    hidden: Sequence[int]
    num: int = 2
    activation: str = "relu"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num)
        x = jnp.concatenate([obs, action], axis=-1)
        return ensemble(self.hidden, 1, self.activation)(x)[..., 0]


def sinusoidal_embedding(t: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
    """t: (batch,) -> (batch, dim) sinusoidal features of the diffusion step (Vaswani et al. 2017)."""
    half = dim // 2
    freqs = jnp.exp(-jnp.log(max_period) * jnp.arange(half, dtype=jnp.float32) / max(half, 1))
    args = t.astype(jnp.float32)[:, None] * freqs[None, :]
    emb = jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[:, :1])], axis=-1)
    return emb
