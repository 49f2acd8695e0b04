"""Evaluation-protocol overhead: `evaluate` (random policy, shifted, 10 x 1000 steps) versus stepping the
same 10 environments in a bare loop with the same actions source. Alternates the two, prints medians.

    python benchmarks/eval_overhead.py [--repeats 5]
"""

import argparse
import statistics
import time

import numpy as np

from gpdp.envs import ActuatorFailureConfig, env_spec, make_env
from gpdp.evaluation import RandomPolicy, episode_seed, evaluate


def bare_loop(env_id: str, episodes: int, seed: int) -> float:
    es = env_spec(env_id)
    rng = np.random.default_rng(seed)
    envs = [make_env(env_id, shift=ActuatorFailureConfig()) for _ in range(episodes)]
    t0 = time.perf_counter()
    for i, env in enumerate(envs):
        env.reset(seed=episode_seed(i, seed))
    alive = list(range(episodes))
    while alive:
        actions = rng.uniform(es.action_low, es.action_high, size=(episodes, es.action_dim)).astype(np.float32)
        still = []
        for i in alive:
            _, _, term, trunc, _ = envs[i].step(actions[i])
            if not (term or trunc):
                still.append(i)
        alive = still
    return time.perf_counter() - t0


def protocol(env_id: str, episodes: int, seed: int) -> float:
    es = env_spec(env_id)
    pol = RandomPolicy(es.action_low, es.action_high, seed)
    t0 = time.perf_counter()
    evaluate(pol, env_id, "shifted", episodes, seed, progress=False)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="Walker2d-v5")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    bare, prot = [], []
    for r in range(a.repeats):
        bare.append(bare_loop(a.env, a.episodes, r))
        prot.append(protocol(a.env, a.episodes, r))
    b, p = statistics.median(bare), statistics.median(prot)
    print(f"bare loop: {b:.3f} s   evaluate(): {p:.3f} s   ratio {p / b:.2f}  "
          f"({a.episodes} episodes x 1000 steps, shifted, medians of {a.repeats})")


if __name__ == "__main__":
    main()
