"""XLA settings chosen per workload. Nothing here imports JAX: the flags only act if set before it loads.

Online SAC (one update of small networks per environment step) runs faster with one thread per matmul:
measured on a 2-core CPU, the jitted SAC update took 4.25-4.41 ms with `--xla_cpu_multi_thread_eigen=false`
against 4.72-4.75 ms without, with bit-identical parameters, and the environment then has the other core to
itself. The offline GPDP update is the other way round (123 vs 132 updates/s), so only `gpdp collect sac`
asks for it. A user's own XLA_FLAGS setting of the same flag always wins.
"""

from __future__ import annotations

import os
import sys

SINGLE_THREAD_MATMUL = "--xla_cpu_multi_thread_eigen=false"


def add_single_threaded_matmuls(env) -> bool:
    """Add SINGLE_THREAD_MATMUL to env's XLA_FLAGS (a mapping of environment variables) unless it sets the flag."""
    flags = env.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" in flags:
        return False
    env["XLA_FLAGS"] = f"{flags} {SINGLE_THREAD_MATMUL}".strip()
    return True


def prefer_single_threaded_matmuls() -> bool:
    """Add SINGLE_THREAD_MATMUL to XLA_FLAGS unless JAX is already loaded or the user set the flag."""
    return "jax" not in sys.modules and add_single_threaded_matmuls(os.environ)
