"""The medium-expert dataset of docs/protocol.md, rolled out from a trained SAC agent.

- expert half: whole episodes of the stochastic SAC policy (SAC-S);
- medium half: the deterministic policy (SAC-D) acts until a switch step drawn uniformly in
  [100, 800), then uniformly random actions until the episode ends.

Each half runs `num_envs` environments in lock-step with one batched policy call per step, made in calls of
`gpdp.rows.POLICY_ROWS` rows whatever `num_envs` is. The dataset is a pure function of (policy, size, seed),
the same for any `num_envs`: episode e of half h resets with a seed derived from
(seed, h, e); the expert's noise for step t of episode e is `normal(fold_in(fold_in(key, e), t))`; the
medium episode's switch step and random actions come from a generator seeded with (seed, h, e). So
any transition can be recomputed on its own, which the tests do.

Completed episodes are kept in order of episode index until the half holds `size // 2` transitions;
the last one is cut to fit and marked truncated (a cut is a time limit, not a terminal state).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gpdp.agents.sac import AUTHORS_RESET_SEED, RESET_SEEDS, Actor, sample_action, to_env
from gpdp.data import OfflineDataset
from gpdp.envs import make_env
from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted
from gpdp.rows import in_rows

EXPERT, MEDIUM = 0, 1
SOURCE_NAMES = ["expert", "medium"]
SWITCH_RANGE = (100, 800)


@dataclass
class _Slot:
    episode: int
    t: int
    switch: int
    rng: np.random.Generator | None
    obs: list
    actions: list
    rewards: list
    next_obs: list
    terms: list
    truncs: list


def episode_reset_seed(seed: int, half: int, episode: int, reset_seeds: str = "protocol") -> int:
    """Reset seed of episode `episode` of half `half`: derived from (seed, half, episode), or with
    reset_seeds="authors" seed + 2203 for every episode (one start state, as the authors' collection)."""
    if reset_seeds == "authors":
        return seed + AUTHORS_RESET_SEED
    if reset_seeds != "protocol":
        raise GPDPError(f"unknown reset seeds {reset_seeds!r}; choose one of {', '.join(RESET_SEEDS)}")
    return int(np.random.SeedSequence([seed, 10 + half, episode]).generate_state(1)[0])


def medium_rng(seed: int, episode: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 20, episode]))


def expert_key(seed: int) -> jax.Array:
    return jax.random.PRNGKey(np.uint32(np.random.SeedSequence([seed, 30]).generate_state(1)[0]))


class BehaviourPolicy:
    """The SAC actor used for collection: batched deterministic and per-(episode, step)-keyed sampling."""

    def __init__(self, params, meta: dict):
        self.meta = meta
        self.net = Actor(tuple(meta["config"]["hidden"]), meta["action_dim"])
        self.params = jax.tree_util.tree_map(jnp.asarray, params)
        self.low = np.asarray(meta["action_low"], np.float32)
        self.high = np.asarray(meta["action_high"], np.float32)

        def det(p, obs):
            return jnp.tanh(self.net.apply({"params": p}, obs)[0])

        def sto(p, obs, key, episodes, steps):
            mean, log_std = self.net.apply({"params": p}, obs)
            keys = jax.vmap(lambda e, t: jax.random.fold_in(jax.random.fold_in(key, e), t))(episodes, steps)
            return jax.vmap(lambda m, s, k: sample_action(m[None], s[None], k)[0][0])(mean, log_std, keys)

        self._det, self._sto = jax.jit(det), jax.jit(sto)

    # both run on POLICY_ROWS rows per call (gpdp.rows), so a dataset does not depend on num_envs

    def deterministic(self, obs: np.ndarray) -> np.ndarray:
        a = in_rows(lambda x, index: self._det(self.params, x), np.asarray(obs, np.float32))
        return to_env(a, self.low, self.high)

    def stochastic(self, obs: np.ndarray, key, episodes: np.ndarray, steps: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        eps, ts = np.asarray(episodes, np.uint32), np.asarray(steps, np.uint32)
        last = len(obs) - 1

        def call(x, index):
            i = np.minimum(index, last)  # padding rows repeat the last row
            return self._sto(self.params, x, key, eps[i], ts[i])

        return to_env(in_rows(call, obs), self.low, self.high)


def load_behaviour_policy(spec: str) -> BehaviourPolicy:
    from gpdp.checkpoint import load_params
    from gpdp.policies import KINDS, resolve_sac_path, shipped_env_ids

    kind, sep, rest = str(spec).partition(":")
    if sep and kind in KINDS and not Path(spec).exists():
        # `gpdp evaluate`'s KIND:PATH: the dataset's recipe, not a kind, decides how the behaviour agent acts
        hint = f"pass {rest!r}" if kind.startswith("sac") else "a dataset is rolled out by a SAC agent"
        raise GPDPError(f"the behaviour policy is an env id or a SAC checkpoint folder, not {spec!r} (a KIND:PATH "
                        f"of gpdp evaluate): {hint}; shipped: {', '.join(shipped_env_ids('sac-d'))}")
    params, meta = load_params(resolve_sac_path(spec), "policy", kind="sac")
    return BehaviourPolicy(params, meta)


class _Stopped(Exception):
    """SIGINT / SIGTERM during a rollout; `args[0]`: the transitions of the half collected so far."""


def _rollout_half(policy: BehaviourPolicy, env_id: str, half: int, target: int, seed: int, num_envs: int,
                  bar=None, reset_seeds: str = "protocol", stop: GracefulStop | None = None) -> list[dict]:
    envs = [make_env(env_id) for _ in range(num_envs)]
    key = expert_key(seed)
    finished: dict[int, dict] = {}
    next_episode = 0
    collected = 0  # transitions in finished episodes with index below every unfinished one
    slots: list[_Slot | None] = [None] * num_envs
    obs = np.zeros((num_envs, envs[0].observation_space.shape[0]), np.float32)
    act_dim = policy.low.shape[0]

    def start(i):
        nonlocal next_episode
        e = next_episode
        next_episode += 1
        o, _ = envs[i].reset(seed=episode_reset_seed(seed, half, e, reset_seeds))
        rng = medium_rng(seed, e) if half == MEDIUM else None
        switch = int(rng.integers(*SWITCH_RANGE)) if rng is not None else -1
        slots[i] = _Slot(e, 0, switch, rng, [], [], [], [], [], [])
        obs[i] = o

    prefix = {"episode": 0, "total": 0}

    def enough() -> bool:
        # episodes are kept in index order; stop once the contiguous finished prefix covers the target
        while prefix["episode"] in finished and prefix["total"] < target:
            prefix["total"] += len(finished[prefix["episode"]]["rewards"])
            prefix["episode"] += 1
        return prefix["total"] >= target

    try:
        for i in range(num_envs):
            start(i)
        while not enough():
            if stop is not None and stop.requested:  # a dataset is written in one piece: there is nothing to keep
                raise _Stopped(collected)
            active = [i for i in range(num_envs) if slots[i] is not None]
            if half == EXPERT:
                eps = np.array([slots[i].episode if slots[i] else 0 for i in range(num_envs)])
                ts = np.array([slots[i].t if slots[i] else 0 for i in range(num_envs)])
                actions = policy.stochastic(obs, key, eps, ts)
            else:
                actions = policy.deterministic(obs)
            for i in active:
                s = slots[i]
                a = actions[i]
                if half == MEDIUM and s.t >= s.switch:
                    a = s.rng.uniform(policy.low, policy.high, size=act_dim).astype(np.float32)
                o2, r, term, trunc, _ = envs[i].step(a)
                s.obs.append(obs[i].copy())
                s.actions.append(np.asarray(a, np.float32))
                s.rewards.append(float(r))
                s.next_obs.append(np.asarray(o2, np.float32))
                s.terms.append(bool(term))
                s.truncs.append(bool(trunc))
                s.t += 1
                obs[i] = o2
                if term or trunc:
                    finished[s.episode] = {"observations": s.obs, "actions": s.actions, "rewards": s.rewards,
                                           "next_observations": s.next_obs, "terminations": s.terms,
                                           "truncations": s.truncs, "switch": s.switch}
                    collected += len(s.rewards)
                    if bar is not None:
                        bar.update(len(s.rewards))
                    slots[i] = None
                    if collected < target:
                        start(i)
            if all(s is None for s in slots):
                break
    finally:
        for env in envs:
            env.close()
    out, total, e = [], 0, 0
    while e in finished and total < target:
        ep = finished[e]
        n = len(ep["rewards"])
        if total + n > target:
            keep = target - total
            ep = {k: (v[:keep] if isinstance(v, list) else v) for k, v in ep.items()}
            if not ep["terminations"][-1]:
                ep["truncations"][-1] = True
            n = keep
        out.append(ep)
        total += n
        e += 1
    if total < target:
        raise GPDPError(f"rollout ended with {total} transitions, fewer than the {target} requested")
    return out


def collect_dataset(policy: BehaviourPolicy, size: int, seed: int, env_id: str | None = None,
                    num_envs: int = 16, progress: bool | None = None, reset_seeds: str = "protocol") -> OfflineDataset:
    """Roll out the medium-expert dataset: size // 2 expert transitions, then size - size // 2 medium ones.

    reset_seeds: "protocol" (every episode from its own start state) or "authors" (every episode reset with
    seed + 2203, so all start in one state; the medium half's deterministic prefix is then one rollout)."""
    from tqdm.auto import tqdm

    env_id = env_id or policy.meta["env_id"]
    if size < 2:
        raise GPDPError("dataset size must be at least 2")
    if reset_seeds not in RESET_SEEDS:
        raise GPDPError(f"unknown reset seeds {reset_seeds!r}; choose one of {', '.join(RESET_SEEDS)}")
    probe = make_env(env_id)
    obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
    probe.close()
    if obs_dim != policy.meta["obs_dim"] or act_dim != policy.meta["action_dim"]:
        raise GPDPError(f"the behaviour policy was trained for obs/action dims {policy.meta['obs_dim']}/"
                        f"{policy.meta['action_dim']}, but {env_id} has {obs_dim}/{act_dim}")
    targets = {EXPERT: size // 2, MEDIUM: size - size // 2}
    parts = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminations",
                             "truncations", "sources")}
    switches = []
    t0 = time.perf_counter()
    with (tqdm(total=size, desc="collect", unit="tr", disable=(None if progress is None else not progress)) as bar,
          GracefulStop("collecting the dataset") as stop):
        for half in (EXPERT, MEDIUM):
            try:
                episodes = _rollout_half(policy, env_id, half, targets[half], seed, num_envs, bar, reset_seeds, stop)
            except _Stopped as exc:
                reached = exc.args[0] + (targets[EXPERT] if half == MEDIUM else 0)
                raise Interrupted("collecting the dataset", reached, size, None, stop.first_signal, kept=False,
                                  resume="run the same command again: it rolls the dataset out from the start "
                                  "(the same seed gives the same dataset)") from None
            for ep in episodes:
                n = len(ep["rewards"])
                parts["observations"].append(np.asarray(ep["observations"], np.float32))
                parts["actions"].append(np.asarray(ep["actions"], np.float32))
                parts["rewards"].append(np.asarray(ep["rewards"], np.float32))
                parts["next_observations"].append(np.asarray(ep["next_observations"], np.float32))
                parts["terminations"].append(np.asarray(ep["terminations"], bool))
                parts["truncations"].append(np.asarray(ep["truncations"], bool))
                parts["sources"].append(np.full(n, half, np.int8))
                if half == MEDIUM:
                    switches.append(ep["switch"])
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    meta = {
        "env_id": env_id,
        "obs_dim": int(obs_dim),
        "action_dim": int(act_dim),
        "action_low": policy.low.tolist(),
        "action_high": policy.high.tolist(),
        "made_by": "gpdp collect dataset (medium-expert recipe, docs/protocol.md)",
        "seed": seed,
        "reset_seeds": reset_seeds,
        "size": size,
        "num_envs": num_envs,
        "source_names": SOURCE_NAMES,
        "medium_switch_steps": switches,
        "behaviour_policy_hash": policy.meta.get("params_hash"),
        "collect_seconds": round(time.perf_counter() - t0, 1),
    }
    return OfflineDataset.from_arrays(arrays, meta)


def collect_dataset_cli(args) -> int:
    from gpdp.data import format_summary, minari_destination, npz_destination
    from gpdp.profiles import DATASET_SETTINGS, behaviour_options

    reset_seeds = behaviour_options(args.profile, {"reset_seeds": args.reset_seeds}, DATASET_SETTINGS)["reset_seeds"]
    policy = load_behaviour_policy(args.policy)
    if args.format == "npz":  # what the write at the end would refuse, before the rollouts
        npz_destination(args.out, args.force)
    else:
        minari_destination(str(args.out), force=args.force)
    t0 = time.perf_counter()
    ds = collect_dataset(policy, args.size, args.seed, env_id=args.env, num_envs=args.num_envs,
                         progress=False if args.quiet else None, reset_seeds=reset_seeds)
    elapsed = time.perf_counter() - t0
    if args.format == "npz":
        ds.save(args.out, force=args.force)
    else:
        ds.to_minari(str(args.out), force=args.force)
    print(format_summary(ds.summary()))
    print(f"collected in {elapsed:.1f} s; wrote {args.out}")
    return 0
