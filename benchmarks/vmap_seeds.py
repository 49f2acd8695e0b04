"""Does training several seeds in one vmapped update cost less than separate runs? (the guidance-fidelity issue)

The same jitted chunk of GPDP (or Diffusion-QL) updates, batch 256 per seed, as `make_chunk_fn` builds it for
one seed, and with `jax.vmap` over K independent states (each with its own initialisation and batch keys):
K seeds' updates in one dispatch. Timed interleaved in one process (so machine drift hits every variant
alike), medians over `--rounds` chunks after compilation. Reported: seed-updates per second, i.e. K x
updates / wall time, against the plain (not vmapped) single-seed chunk the trainer runs. Run with nothing else on
the machine.

    python benchmarks/vmap_seeds.py --seeds 1,2,3 --rounds 15
    python benchmarks/vmap_seeds.py --agent dql --updates 20
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from gpdp.agents.gpdp import GPDP, GPDPConfig
from gpdp.bench import _random_data
from gpdp.training import chunk_fn, make_chunk_fn


def vmapped_chunk(update, batch_size: int, num_updates: int):
    """jit(states (K, ...), data, root_keys (K, 2), start) -> states: K runs advanced by num_updates each."""
    return jax.jit(jax.vmap(chunk_fn(update, batch_size, num_updates), in_axes=(0, None, 0, None)),
                   donate_argnums=(0,))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agent", choices=("gpdp", "dql"), default="gpdp")
    p.add_argument("--seeds", default="1,2,3", help="numbers of seeds per update to compare")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--updates", type=int, default=None, help="updates per chunk (default: 100 gpdp, 20 dql)")
    args = p.parse_args()
    if args.agent == "dql":
        from gpdp.agents.diffusion_ql import DQL, DQLConfig

        agent = DQL(DQLConfig(), 17, 6)
    else:
        agent = GPDP(GPDPConfig(), 17, 6)
    updates = args.updates or (20 if args.agent == "dql" else 100)
    data = _random_data(100_000)
    runs = {}
    plain = make_chunk_fn(agent.update, 256, updates)
    state, _ = plain(agent.init(jax.random.PRNGKey(0)), data, jax.random.PRNGKey(1), jnp.uint32(0))
    jax.block_until_ready(state)
    runs["plain"] = {"chunk": lambda st, d, k, t: plain(st, d, k, t), "states": state,
                     "keys": jax.random.PRNGKey(1), "times": [], "k": 1}
    for k in (int(x) for x in args.seeds.split(",")):
        chunk = vmapped_chunk(agent.update, 256, updates)
        states = jax.vmap(agent.init)(jax.random.split(jax.random.PRNGKey(0), k))
        keys = jax.random.split(jax.random.PRNGKey(1), k)
        states, _ = chunk(states, data, keys, jnp.uint32(0))
        jax.block_until_ready(states)
        runs[k] = {"chunk": chunk, "states": states, "keys": keys, "times": [], "k": k}
    for r in range(args.rounds):
        for run in runs.values():
            t0 = time.perf_counter()
            run["states"], _ = run["chunk"](run["states"], data, run["keys"], jnp.uint32((r + 1) * updates))
            jax.block_until_ready(run["states"])
            run["times"].append(time.perf_counter() - t0)
    print(f"{args.agent}: batch 256 per seed, {updates} updates per chunk, {args.rounds} rounds, medians")
    base = updates / statistics.median(runs["plain"]["times"])
    for name, run in runs.items():
        k = run["k"]
        rate = k * updates / statistics.median(run["times"])
        label = "one seed, not vmapped (the trainer)" if name == "plain" else f"K = {k} seeds vmapped"
        print(f"{label:36s} {rate:7.1f} seed-updates/s ({rate / k:6.1f} per seed; {rate / base:4.2f}x the trainer)")


if __name__ == "__main__":
    main()
