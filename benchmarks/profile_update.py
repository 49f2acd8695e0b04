"""Per-kernel profile of the jitted GPDP update (batch 256): traces one chunk of updates with the JAX
profiler and sums the duration of every XLA kernel (thunk) by kind, in thread-milliseconds per update.

    python benchmarks/profile_update.py                  # 50 updates, prints the table
    python benchmarks/profile_update.py --batch 128

Kinds: `ynn_fusion` are matmuls (with their fused elementwise epilogues) run by XLA's YNNPACK library,
`dot` the matmuls left to Eigen (mostly weight gradients X^T dY), the rest elementwise loop fusions:
Mish and its derivative (`minimum_exponential`, `divide_select`, `select_multiply`, `multiply_select`),
Adam and the Polyak step (`multiply_add`), layout copies. Thread time, not wall time: with two cores
busy the wall time per update is about half the total. Tracing itself adds some overhead.
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import tempfile

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from gpdp.agents.gpdp import GPDP, GPDPConfig  # noqa: E402
from gpdp.bench import _random_data  # noqa: E402
from gpdp.training import make_chunk_fn  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--updates", type=int, default=50)
    p.add_argument("--activation", default="mish")
    args = p.parse_args()

    agent = GPDP(GPDPConfig(activation=args.activation), 17, 6)
    data = _random_data(100_000)
    chunk = make_chunk_fn(agent.update, args.batch, args.updates)
    state = agent.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    state, _ = chunk(state, data, key, jnp.uint32(0))
    jax.block_until_ready(state)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            state, _ = chunk(state, data, key, jnp.uint32(args.updates))
            jax.block_until_ready(state)
        profile = jax.profiler.ProfileData.from_file(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0])
        kinds: collections.Counter = collections.Counter()
        for plane in profile.planes:
            for line in plane.lines:
                for ev in line.events:
                    name = ev.name
                    if name.startswith(("Thunk", "$", "Slinky", "Pjit", "end:")) or name.startswith("while"):
                        continue  # containers and host-side events, not kernels
                    kinds[re.sub(r"[._]\d+$", "", name)] += ev.duration_ns
    total = sum(kinds.values())
    print(f"GPDP update, batch {args.batch}, {args.activation}: kernel thread-time per update "
          f"{total / 1e6 / args.updates:.2f} ms")
    print("| kernel kind | thread-ms / update | share |")
    print("|---|---:|---:|")
    for name, ns in kinds.most_common(14):
        print(f"| {name} | {ns / 1e6 / args.updates:.3f} | {100 * ns / total:.1f} % |")


if __name__ == "__main__":
    main()
