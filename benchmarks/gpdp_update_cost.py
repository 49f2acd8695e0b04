"""Where the GPDP (or Diffusion-QL) update's time goes: the same jitted update (batch 256, 3 x 256 networks) with its
activation and optimizer swapped, timed interleaved in one process so that machine drift hits every
variant alike. Medians over `--rounds` chunks of `--updates` updates each, after compilation.

    python benchmarks/gpdp_update_cost.py                 # all variants, 25 rounds (about 6 minutes)
    python benchmarks/gpdp_update_cost.py --variants mish,mish-jvp,mish-2div --rounds 20
    python benchmarks/gpdp_update_cost.py --agent dql --variants mish,mish-jvp,mish-2div --rounds 20

Variants: `mish` (gpdp.nets.mish, a custom_vjp that recomputes the derivative from x in the backward
pass with one division), `mish-jvp` (the same formulas as a custom_jvp rule, which computes and stores
the derivative in the forward pass), `mish-2div` (custom_jvp with the derivative's sigmoid as a second
division, the form before commit acc9136, 2026-12-14), `relu` (no transcendental at all: a lower bound on the
cost of any activation), and `+sgd` after any of them (plain SGD instead of Adam: a lower bound on the optimizer's
cost). Only `mish` + Adam is the paper's update; the others are measuring sticks, not options. Run with
nothing else on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import optax

from gpdp import nets
from gpdp.agents.gpdp import GPDP, GPDPConfig
from gpdp.bench import _random_data
from gpdp.training import make_chunk_fn


def custom_jvp_mish(derivative):
    """nets.mish's forward as a custom_jvp whose rule computes derivative(x, e, n) in the forward pass."""

    @jax.custom_jvp
    def f(x):
        return nets.mish(x)

    @f.defjvp
    def _rule(primals, tangents):
        (x,), (dx,) = primals, tangents
        e, n = nets._mish_parts(x)
        return f(x), jnp.where(x > 20.0, 1.0, derivative(x, e, n)) * dx

    return f


def _one_division(x, e, n):
    r = 1.0 / (n + 2.0)
    return n * r + 4.0 * x * e * (1.0 + e) * r * r


def _two_divisions(x, e, n):
    t = n / (n + 2.0)
    return t + x * (1.0 - t * t) * (e / (1.0 + e))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agent", choices=("gpdp", "dql"), default="gpdp")
    p.add_argument("--variants", default="mish,mish-jvp,mish-2div,mish+sgd,relu,relu+sgd")
    p.add_argument("--rounds", type=int, default=25)
    p.add_argument("--updates", type=int, default=None, help="updates per chunk (default: 100 gpdp, 20 dql)")
    args = p.parse_args()
    if args.agent == "dql":
        from gpdp.agents.diffusion_ql import DQL as agent_cls
        from gpdp.agents.diffusion_ql import DQLConfig as config_cls
    else:
        agent_cls, config_cls = GPDP, GPDPConfig
    args.updates = args.updates or (20 if args.agent == "dql" else 100)

    nets.ACTIVATIONS.setdefault("mish-2div", custom_jvp_mish(_two_divisions))
    nets.ACTIVATIONS.setdefault("mish-jvp", custom_jvp_mish(_one_division))
    data = _random_data(100_000)
    runs = {}
    for v in args.variants.split(","):
        act, _, opt = v.partition("+")
        agent = agent_cls(config_cls(activation=act), 17, 6)
        if opt == "sgd":
            agent.opt = optax.sgd(agent.config.learning_rate)
        elif opt:
            raise SystemExit(f"unknown optimizer suffix {opt!r} in {v!r}")
        chunk = make_chunk_fn(agent.update, 256, args.updates)
        state = agent.init(jax.random.PRNGKey(0))
        state, _ = chunk(state, data, jax.random.PRNGKey(1), jnp.uint32(0))
        jax.block_until_ready(state)
        runs[v] = {"chunk": chunk, "state": state, "times": []}
    for r in range(args.rounds):
        for run in runs.values():
            t0 = time.perf_counter()
            run["state"], _ = run["chunk"](run["state"], data, jax.random.PRNGKey(1),
                                           jnp.uint32((r + 1) * args.updates))
            jax.block_until_ready(run["state"])
            run["times"].append(time.perf_counter() - t0)
    for v, run in runs.items():
        ts = run["times"]
        print(f"{v:10s} median {args.updates / statistics.median(ts):6.1f}   best {args.updates / min(ts):6.1f}"
              f"   worst {args.updates / max(ts):6.1f}  updates/s")


if __name__ == "__main__":
    main()
