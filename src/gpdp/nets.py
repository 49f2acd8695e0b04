"""Network building blocks (no algorithm logic): MLP, Mish, sinusoidal step embedding, ensembles."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from gpdp.kernels import dot_general_for


def _mish_parts(x: jax.Array):
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    return e, n


@jax.custom_vjp
def mish(x: jax.Array) -> jax.Array:
    """Mish (Misra 2019), x tanh(softplus(x)), with a single exponential.

    With e = exp(x): tanh(log(1 + e)) = ((1 + e)^2 - 1) / ((1 + e)^2 + 1) = n / (n + 2), n = e (e + 2).
    For x > 20 the ratio is 1 to float32 precision, so x is returned there (and exp cannot overflow).

    The derivative (below) is recomputed from x in the backward pass instead of being computed and stored
    by the forward pass (a custom_jvp rule). Measured interleaved on the 2-core CPU with
    `benchmarks/gpdp_update_cost.py` (medians, updates/s): Diffusion-QL, which differentiates through the
    whole sampler, 52.3 against 48.2 (custom_jvp, one division) and 50.5 (custom_jvp, two divisions); GPDP
    139.5 against 139.9 and 138.8, the same within noise. Being a custom_vjp, it supports reverse mode
    (grad, vjp) but not forward mode (jvp, jacfwd).
    """
    e, n = _mish_parts(x)
    return jnp.where(x > 20.0, x, x * n / (n + 2.0))


def _mish_fwd(x):
    return mish(x), x


def _mish_bwd(x, g):
    # d/dx x tanh(sp(x)) = t + x (1 - t^2) sigmoid(x), t = n / (n + 2). With r = 1 / (n + 2):
    # 1 - t^2 = 4 (n + 1) r^2 = 4 (1 + e)^2 r^2 and sigmoid(x) = e / (1 + e), so it is t + 4 x e (1 + e) r^2,
    # one division.
    e, n = _mish_parts(x)
    r = 1.0 / (n + 2.0)
    return (g * jnp.where(x > 20.0, 1.0, n * r + 4.0 * x * e * (1.0 + e) * r * r),)


mish.defvjp(_mish_fwd, _mish_bwd)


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
    precision: str = "float32"
    """Matmul precision (gpdp.kernels.MATMUL_PRECISIONS): float32, or bfloat16 operands with float32
    accumulation in the forward and backward products (parameters and everything else stay float32)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = activation(self.activation)
        dot = dot_general_for(self.precision)
        dt = COMPUTE_DTYPE[0]
        if dt is not None:  # experimental (benchmarks/precision_update.py): matmuls and activations in dt
            x = x.astype(dt)
        for width in self.hidden:
            x = act(nn.Dense(width, dtype=dt, dot_general=dot)(x))
        out = nn.Dense(self.out_dim, dtype=dt, dot_general=dot)(x)
        return out if dt is None else out.astype(jnp.float32)


# The dtype MLPs compute in when traced: every operation, not only the matmuls (None: float32, the default;
# parameters stay float32 either way). XLA's route to bfloat16, measured slower than float32 on the CPU
# (benchmarks/precision_update.py); a one-element list so that benchmark can set it before tracing. The
# user option is MLP.precision.
COMPUTE_DTYPE: list = [None]


class QEnsemble(nn.Module):
    """`num` independent Q networks on (obs, action): returns (num, batch)."""

    hidden: Sequence[int]
    num: int = 2
    activation: str = "relu"
    precision: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num)
        x = jnp.concatenate([obs, action], axis=-1)
        return ensemble(self.hidden, 1, self.activation, self.precision)(x)[..., 0]


def sinusoidal_embedding(t: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
    """t: (batch,) -> (batch, dim) sinusoidal features of the diffusion step (Vaswani et al. 2017)."""
    half = dim // 2
    freqs = jnp.exp(-jnp.log(max_period) * jnp.arange(half, dtype=jnp.float32) / max(half, 1))
    args = t.astype(jnp.float32)[:, None] * freqs[None, :]
    emb = jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[:, :1])], axis=-1)
    return emb
