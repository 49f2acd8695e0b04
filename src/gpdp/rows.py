"""Policy calls at one batch shape, so that an episode's numbers do not depend on the episodes beside it.

XLA's CPU matmul picks its kernel by the shape of the product, and different kernels sum in different
orders: the same observation gives float32 actions that differ by about 1e-7 in a batch of 1, 3 or 30
(measured for the shipped SAC actor on an AVX2 EPYC: row 0 fell into four groups over batch sizes 1-256).
Walker2d amplifies such a difference into a different episode (SAC-D from reset seed 2301 returned 4073.96
in a batch of 3 and 4153.03 alone). Within one shape a row's result depends on that row only: the same row
gave the same bits at every position and beside any other rows (tests/test_rows.py checks this).

So every jitted policy call in gpdp runs on exactly `POLICY_ROWS` rows: a smaller batch is padded, a larger
one is cut into calls of that many rows. And a stochastic policy draws row i's noise from its own key,
`fold_in(fold_in(key, t), i)` for the policy's t-th call, instead of one draw for the whole batch. An
evaluation episode is then a pure function of (policy, seed, its index): `--episodes 1` repeats episode 0
of `--episodes 10`, and a dataset has one hash for any `num_envs`.

16 is the collection's default number of environments, so datasets collected with the default are the ones
collected before this rule; a GPU's kernels may still differ between shapes, and one shape keeps them out.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

POLICY_ROWS = 16


def in_rows(call: Callable[[np.ndarray, np.ndarray], np.ndarray], x: np.ndarray,
            rows: int = POLICY_ROWS) -> np.ndarray:
    """Apply `call(chunk, index)` to `x` (batch, ...) in chunks of exactly `rows` rows.

    `index` (rows,) uint32 holds each chunk row's position in `x` (padding rows continue the count); the
    last chunk is padded with copies of its final row, and only the real rows of each result are kept."""
    x = np.asarray(x)
    n = x.shape[0]
    if n == 0:
        raise ValueError("in_rows needs at least one row")
    out = []
    for start in range(0, n, rows):
        chunk = x[start:start + rows]
        m = chunk.shape[0]
        if m < rows:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], rows - m, axis=0)])
        index = np.arange(start, start + rows, dtype=np.uint32)
        out.append(np.asarray(call(chunk, index))[:m])
    return out[0] if len(out) == 1 else np.concatenate(out)


def row_keys(key, t, index):
    """One raw PRNG key per row: `fold_in(fold_in(key, t), index[i])` (traceable; call inside a jit)."""
    import jax

    step = jax.random.fold_in(key, t)
    return jax.vmap(lambda i: jax.random.fold_in(step, i))(index)
