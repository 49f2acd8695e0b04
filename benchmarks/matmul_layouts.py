"""256 x 256 x 256 products in the three layouts a network's training step needs, by route: XLA float32, XLA
with bfloat16 operands (float32 accumulation), and gpdp.kernels' AMX kernel. Why the bfloat16 option has its
own kernel: XLA's CPU backend runs only the forward layout in bfloat16.

    fwd: X @ W     dx: G @ W^T     dW: X^T @ G

Each product sits in a lax.scan of 300 (so per-call dispatch is amortised) with a 256 x 256 add feeding it
(the loop alone is measured too). Best of 5 runs. Run with nothing else on the machine.

    python benchmarks/matmul_layouts.py
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from gpdp import kernels

R = 300


def per_iteration_us(op) -> float:
    xs = jax.random.normal(jax.random.PRNGKey(0), (R, 256, 256))
    w = jax.random.normal(jax.random.PRNGKey(1), (256, 256))

    def body(c, x):
        y = op(x + c[0, 0] * 1e-9, w)
        return c + y[:1, :1] * 1e-9, None

    f = jax.jit(lambda xs: jax.lax.scan(body, jnp.zeros((256, 256)), xs)[0])
    f(xs).block_until_ready()
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        f(xs).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / R


def main() -> None:
    bf = lambda a: a.astype(jnp.bfloat16)
    f32 = jnp.float32
    routes = {
        "XLA float32": {"fwd": lambda x, w: x @ w, "dx": lambda x, w: x @ w.T, "dW": lambda x, w: x.T @ w},
        "XLA bfloat16 operands": {
            "fwd": lambda x, w: jnp.dot(bf(x), bf(w), preferred_element_type=f32),
            "dx": lambda x, w: jnp.dot(bf(x), bf(w).T, preferred_element_type=f32),
            "dW": lambda x, w: jnp.dot(bf(x).T, bf(w), preferred_element_type=f32)},
        "AMX kernel (bfloat16)": {
            "fwd": lambda x, w: kernels._product(x, w),
            "dx": lambda x, w: kernels._product(x, w, trans_b=True),
            "dW": lambda x, w: kernels._product(x, w, trans_a=True)},
    }
    print(f"bfloat16 route here: {kernels.acceleration()}")
    loop = per_iteration_us(lambda x, w: x)
    print(f"loop alone: {loop:.1f} us per iteration (subtracted below)")
    print("| route | layout | us per product | GFLOP/s |")
    print("|---|---|---:|---:|")
    for route, ops in routes.items():
        for layout, op in ops.items():
            us = per_iteration_us(op) - loop
            print(f"| {route} | {layout} | {us:.1f} | {2 * 256**3 / us / 1e3:.0f} |", flush=True)


if __name__ == "__main__":
    main()
