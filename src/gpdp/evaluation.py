"""The evaluation protocol of docs/protocol.md, and the results record.

All episodes of a condition step together: one batched `policy.act(observations)` call per time step
on the observations of every episode (finished episodes keep their last observation, so the batch
shape never changes and a jitted policy compiles once); only the still-running episodes are stepped.
gpdp's policies act on that batch in calls of `gpdp.rows.POLICY_ROWS` rows and draw episode n's noise from
its own key, so an episode does not depend on how many run beside it: `episodes=1` repeats episode 0 of
`episodes=10` exactly. Each condition record says so (`policy_rows`); a record without it was made before
this rule, when episodes depended on the batch size.

Episode n (0-based) of a run with seed `s` resets its environment with `s + 2203 + n * 7**n`: with
`s = 0` these are the seeds of the authors' evaluation code (`episode_seeds="protocol"`, ours). Their code
uses those numbers only as global numpy/torch seeds and resets every episode's environment with its module
constant 2203 (`episode_seeds="authors"`: `s + 2203` for every episode), so there only the policy's random
stream differs between episodes, and a deterministic policy repeats one rollout ten times (the paper's SAC-D
average equals its maximum). A policy with a `seed(int)` method is reseeded with `s` at the start of each
condition, so a run is a pure function of (policy, seed, episode_seeds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from gpdp.envs import ActuatorFailureConfig, default_shift, make_env, normalized_score
from gpdp.errors import GPDPError
from gpdp.rows import POLICY_ROWS

CONDITIONS = ("normal", "shifted")
EPISODE_SEEDS = ("protocol", "authors")
RECORD_SCHEMA = 1


@runtime_checkable
class Policy(Protocol):
    def act(self, observations: np.ndarray) -> np.ndarray:
        """observations: (batch, obs_dim) -> actions: (batch, action_dim)."""
        ...


def episode_seed(n: int, seed: int = 0, episode_seeds: str = "protocol") -> int:
    """Reset seed of evaluation episode n: `2203 + n * 7**n` (protocol) or `2203` (authors), plus the run's seed."""
    if episode_seeds not in EPISODE_SEEDS:
        raise GPDPError(f"unknown episode seeds {episode_seeds!r}; choose one of {', '.join(EPISODE_SEEDS)}")
    return int(seed + 2203 + (n * 7**n if episode_seeds == "protocol" else 0))


class RandomPolicy:
    """Uniform random actions in the action space's bounds; row i draws from its own generator, seeded with
    (seed, i), so an episode's actions do not depend on the episodes beside it."""

    def __init__(self, low: np.ndarray, high: np.ndarray, seed: int = 0):
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)
        self.seed(seed)

    def seed(self, seed: int) -> None:
        self._seed = seed
        self._rows: list[np.random.Generator] = []

    def act(self, observations: np.ndarray) -> np.ndarray:
        n = observations.shape[0]
        while len(self._rows) < n:
            self._rows.append(np.random.default_rng([self._seed, len(self._rows)]))
        return np.stack([self._rows[i].uniform(self.low, self.high) for i in range(n)]).astype(np.float32)


@dataclass
class EpisodeResult:
    seed: int
    total_return: float
    length: int
    rewards: np.ndarray  # (length,) per-step rewards
    observations: np.ndarray | None = None  # (length, obs_dim): the state each action was taken in, if recorded

    def to_dict(self, with_rewards: bool = True) -> dict[str, Any]:
        d: dict[str, Any] = {"seed": self.seed, "return": self.total_return, "length": self.length}
        if with_rewards:
            d["rewards"] = [float(r) for r in self.rewards]
        return d


def run_episodes(policy: Policy, env_id: str, seeds: list[int], shift: ActuatorFailureConfig | None = None,
                 progress: bool | None = None, desc: str = "evaluate",
                 record_observations: bool = False) -> list[EpisodeResult]:
    """Run one episode per seed, all in lock-step with one batched policy call per time step.
    `record_observations`: keep the observation each action was taken on (EpisodeResult.observations)."""
    from tqdm.auto import tqdm

    envs = [make_env(env_id, shift=shift) for _ in seeds]
    try:
        obs0 = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
        obs = np.stack(obs0).astype(np.float32)
        n = len(envs)
        alive = np.ones(n, dtype=bool)
        rewards: list[list[float]] = [[] for _ in range(n)]
        seen: list[list[np.ndarray]] = [[] for _ in range(n)]
        horizon = envs[0].spec.max_episode_steps if envs[0].spec else None
        bar = tqdm(total=horizon, desc=desc, unit="step", disable=(None if progress is None else not progress),
                   leave=False)
        lo, hi = envs[0].action_space.low, envs[0].action_space.high
        while alive.any():
            actions = np.asarray(policy.act(obs))
            if actions.shape != (n, lo.shape[0]):
                raise GPDPError(f"policy returned actions of shape {actions.shape}, expected {(n, lo.shape[0])}")
            if not np.isfinite(actions).all():
                raise GPDPError("policy returned a non-finite action")
            actions = np.clip(actions, lo, hi)
            for i in np.flatnonzero(alive):
                if record_observations:
                    seen[i].append(obs[i].copy())
                o, r, terminated, truncated, _ = envs[i].step(actions[i])
                obs[i] = o
                rewards[i].append(float(r))
                if terminated or truncated:
                    alive[i] = False
            bar.update(1)
        bar.close()
    finally:
        for env in envs:
            env.close()
    return [EpisodeResult(int(s), float(np.sum(r, dtype=np.float64)), len(r), np.asarray(r),
                          np.stack(o) if record_observations else None)
            for s, r, o in zip(seeds, rewards, seen, strict=True)]


def summarize(episodes: list[EpisodeResult], env_id: str) -> dict[str, Any]:
    rets = np.array([e.total_return for e in episodes], dtype=np.float64)
    lengths = np.array([e.length for e in episodes])
    avg = float(rets.mean())
    out = {
        "average": avg,
        "maximum": float(rets.max()),
        "minimum": float(rets.min()),
        "median": float(np.median(rets)),
        "std": float(rets.std()),
        "mean_length": float(lengths.mean()),
        "normalized_average": normalized_score(env_id, avg),
        "normalized_maximum": normalized_score(env_id, float(rets.max())),
    }
    return out


def evaluate(policy: Policy, env_id: str, condition: str = "normal", episodes: int = 10, seed: int = 0,
             shift: ActuatorFailureConfig | None = None, progress: bool | None = None,
             episode_seeds: str = "protocol") -> dict[str, Any]:
    """Evaluate `policy` on `episodes` episodes of one condition; returns the condition's record."""
    if condition not in CONDITIONS:
        raise GPDPError(f"unknown condition {condition!r}; choose one of {', '.join(CONDITIONS)}")
    if episodes < 1:
        raise GPDPError("episodes must be >= 1")
    if condition == "shifted":
        shift = shift or default_shift(env_id)
    else:
        shift = None
    if hasattr(policy, "seed"):
        policy.seed(seed)
    seeds = [episode_seed(n, seed, episode_seeds) for n in range(episodes)]
    results = run_episodes(policy, env_id, seeds, shift=shift, progress=progress, desc=condition)
    rec = summarize(results, env_id)
    rec["episodes"] = [e.to_dict() for e in results]
    rec["shift"] = shift.to_dict() if shift else None
    rec["episode_seeds"] = episode_seeds
    rec["policy_rows"] = POLICY_ROWS
    return rec


def evaluation_record(policy_spec: str, env_id: str, conditions: dict[str, dict], seed: int,
                      episodes: int, extra_config: dict | None = None,
                      episode_seeds: str = "protocol") -> dict[str, Any]:
    from gpdp.checkpoint import provenance

    return {
        "schema": RECORD_SCHEMA,
        "kind": "gpdp-evaluation",
        "policy": policy_spec,
        "env_id": env_id,
        "config": {"episodes": episodes, "seed": seed,
                   "episode_seed_rule": episode_seeds,
                   "episode_seeds": [episode_seed(n, seed, episode_seeds) for n in range(episodes)],
                   **(extra_config or {})},
        **provenance(),
        "conditions": conditions,
    }


def format_table(rows: dict[str, dict[str, dict]]) -> str:
    """rows: {policy_name: {condition: record}} -> a Markdown table of average / max / std / length."""
    lines = ["| policy | condition | average | maximum | std | mean length | normalised avg |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for name, conds in rows.items():
        for cond, rec in conds.items():
            norm = rec.get("normalized_average")
            lines.append(f"| {name} | {cond} | {rec['average']:.2f} | {rec['maximum']:.2f} | {rec['std']:.2f} | "
                         f"{rec['mean_length']:.1f} | {'' if norm is None else f'{norm:.1f}'} |")
    return "\n".join(lines)
