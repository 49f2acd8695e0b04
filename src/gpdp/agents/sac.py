"""Soft Actor-Critic (Haarnoja et al. 2018, "SAC Algorithms and Applications") with automatic entropy
tuning: the behaviour policy that makes the offline dataset, and the SAC-S / SAC-D baselines.

Update order (one jitted function, `update`): critic TD step on r + gamma (1 - terminated)
(min target Q(s', a') - alpha log pi(a'|s')), actor step on alpha log pi - min Q, temperature step on
-log alpha (log pi + target entropy), Polyak update of the target critics.

The agent works in the normalised action space [-1, 1]^d (the tanh's range) and `to_env` maps it to the
environment's bounds. Randomness: every update key is `fold_in(root, step)` of one root key, and the
exploration noise, the warm-up actions and the replay sampling come from numpy generators whose states the
checkpoint saves, so a resumed run draws exactly what an uninterrupted run would.

Acting during training runs on the host (`host_actor`, numpy): XLA runs one executable at a time on the CPU,
so a jitted action had to wait for the update in flight (measured: 0.10 ms alone, 4.2 ms right after an
update was dispatched). On the host it overlaps the update, and so do the environment step and the
replay sampling; the action of step t uses the actor from two updates before (see `train_sac`).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from gpdp.agents.action_log import CHUNK_STEPS, LEGACY, ActionLog
from gpdp.checkpoint import (
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    drop_log_rows_after,
    load_params,
    output_folder,
    params_hash,
    provenance,
    read_json,
    record_run_start,
    save_params,
    training_lock,
    tree_from_bytes,
    tree_to_bytes,
)
from gpdp.envs import make_env
from gpdp.errors import CheckpointError, GPDPError
from gpdp.interrupt import GracefulStop, Interrupted
from gpdp.rows import in_rows, row_keys

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
KIND = "sac"


@dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (defaults: the usual MuJoCo settings of Haarnoja et al. 2018)."""

    env_id: str = "Walker2d-v5"
    """Gymnasium environment id."""
    total_steps: int = 1_000_000
    """Environment steps (one gradient update per step after warm-up)."""
    seed: int = 0
    """Seed for the environment episodes, network initialisation, exploration and replay sampling."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and both critics."""
    learning_rate: float = 3e-4
    """Adam learning rate for actor, critics and temperature."""
    batch_size: int = 256
    """Replay mini-batch size."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (transitions)."""
    warmup_steps: int = 10_000
    """Uniform-random actions and no updates for this many steps."""
    discount: float = 0.99
    """Discount factor gamma."""
    polyak: float = 0.005
    """Soft target update rate."""
    target_entropy: float | None = None
    """Target entropy for the temperature; None means -action_dim."""
    init_temperature: float = 1.0
    """Initial entropy temperature alpha (automatic tuning only)."""
    alpha: float | None = None
    """Fixed entropy weight alpha; None tunes it automatically toward `target_entropy` (the authors' SAC fixes
    0.2: `--profile authors`)."""
    reset_seeds: str = "protocol"
    """How training episodes reset: protocol (episode e with a seed derived from (seed, e), so every episode
    starts from its own state) or authors (every episode with seed + 2203, one start state, as the authors'
    training loop does)."""
    eval_every: int = 20_000
    """Evaluate the deterministic policy every this many steps."""
    eval_episodes: int = 5
    """Episodes per periodic evaluation."""
    checkpoint_every: int = 50_000
    """Checkpoint (params, optimiser, replay buffer, RNG) at the first episode end after this many steps."""

    def __post_init__(self):
        check_sac_config(self)


class Batch(NamedTuple):
    observations: jax.Array  # (batch, obs_dim)
    actions: jax.Array  # (batch, action_dim), normalised to [-1, 1]
    rewards: jax.Array  # (batch,)
    next_observations: jax.Array  # (batch, obs_dim)
    terminations: jax.Array  # (batch,) float 0/1


class Actor(nn.Module):
    """obs (batch, obs_dim) -> mean, log_std (batch, action_dim) of the pre-tanh Gaussian."""

    hidden: tuple[int, ...]
    action_dim: int

    @nn.compact
    def __call__(self, obs):
        x = obs
        for w in self.hidden:
            x = nn.relu(nn.Dense(w)(x))
        mean = nn.Dense(self.action_dim)(x)
        log_std = jnp.clip(nn.Dense(self.action_dim)(x), LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std


class Critic(nn.Module):
    """Twin Q: (obs, action) -> (2, batch)."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, obs, action):
        from gpdp.nets import MLP

        x = jnp.concatenate([obs, action], axis=-1)
        return jnp.stack([MLP(self.hidden, 1, "relu")(x)[..., 0] for _ in range(2)])


def host_actor(params, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
    """`Actor` in numpy for one small batch: tanh(mean) if `noise` is None, else tanh(mean + std * noise).

    `params` are the actor's parameters as numpy arrays (flax names: Dense_0 ... Dense_{k-1} hidden,
    then the mean head and the log-std head). Equal to the jitted actor up to float32 rounding.
    """
    n = len(params)
    x = obs
    for i in range(n - 2):
        layer = params[f"Dense_{i}"]
        x = np.maximum(x @ layer["kernel"] + layer["bias"], 0.0)
    mean = x @ params[f"Dense_{n - 2}"]["kernel"] + params[f"Dense_{n - 2}"]["bias"]
    if noise is None:
        return np.tanh(mean)
    log_std = np.clip(x @ params[f"Dense_{n - 1}"]["kernel"] + params[f"Dense_{n - 1}"]["bias"],
                      LOG_STD_MIN, LOG_STD_MAX)
    return np.tanh(mean + np.exp(log_std) * noise)


def sample_action(mean, log_std, key):
    """Reparameterised tanh-Gaussian sample and its log-density (batch,)."""
    std = jnp.exp(log_std)
    u = mean + std * jax.random.normal(key, mean.shape)
    a = jnp.tanh(u)
    logp_u = -0.5 * (((u - mean) / std) ** 2 + 2 * log_std + jnp.log(2 * jnp.pi))
    # log |d tanh(u)/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return a, jnp.sum(logp_u - log_det, axis=-1)


@struct.dataclass
class SACState:
    actor: Any
    critic: Any
    target_critic: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    updates: jax.Array


class SAC:
    """Networks, optimiser and the pure update/act functions for one configuration."""

    def __init__(self, config: SACConfig, obs_dim: int, action_dim: int):
        self.config = config
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.actor_net = Actor(tuple(config.hidden), action_dim)
        self.critic_net = Critic(tuple(config.hidden))
        self.opt = optax.adam(config.learning_rate)
        self.target_entropy = (-float(action_dim) if config.target_entropy is None
                               else float(config.target_entropy))
        self.update = jax.jit(self._update)
        # the training loop's form: the key is folded inside the executable, one dispatch per step
        self.update_at = jax.jit(lambda state, batch, root, step: self._update(state, batch,
                                                                                 jax.random.fold_in(root, step)))
        self.act_deterministic = jax.jit(self._act_deterministic)

    def init(self, key) -> SACState:
        k1, k2 = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_dim))
        act = jnp.zeros((1, self.action_dim))
        actor = self.actor_net.init(k1, obs)["params"]
        critic = self.critic_net.init(k2, obs, act)["params"]
        log_alpha = jnp.asarray(np.log(self.config.init_temperature), dtype=jnp.float32)
        target = jax.tree_util.tree_map(jnp.copy, critic)  # a copy: the target must not alias the critic
        return SACState(actor=actor, critic=critic, target_critic=target, log_alpha=log_alpha,
                        actor_opt=self.opt.init(actor), critic_opt=self.opt.init(critic),
                        alpha_opt=self.opt.init(log_alpha), updates=jnp.zeros((), jnp.int32))

    def _update(self, state: SACState, batch: Batch, key) -> tuple[SACState, dict]:
        cfg = self.config
        k_next, k_pi = jax.random.split(key)
        fixed = cfg.alpha is not None
        alpha = jnp.asarray(cfg.alpha, jnp.float32) if fixed else jnp.exp(state.log_alpha)

        # critic: soft Bellman target with a terminal mask (truncation is not termination)
        mean, log_std = self.actor_net.apply({"params": state.actor}, batch.next_observations)
        next_a, next_logp = sample_action(mean, log_std, k_next)
        target_q = self.critic_net.apply({"params": state.target_critic}, batch.next_observations, next_a).min(0)
        y = batch.rewards + cfg.discount * (1.0 - batch.terminations) * (target_q - alpha * next_logp)
        y = jax.lax.stop_gradient(y)

        def critic_loss(p):
            q = self.critic_net.apply({"params": p}, batch.observations, batch.actions)
            return ((q - y[None]) ** 2).mean(axis=1).sum(), q.mean()

        (c_loss, q_mean), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
        c_upd, critic_opt = self.opt.update(c_grad, state.critic_opt, state.critic)
        critic = optax.apply_updates(state.critic, c_upd)

        # actor: minimise alpha log pi - min Q. As in the original softlearning implementation, all three
        # losses use the parameters from before this update, which leaves the critic and actor steps
        # independent so that XLA can run them concurrently on the CPU's cores.
        def actor_loss(p):
            m, ls = self.actor_net.apply({"params": p}, batch.observations)
            a, logp = sample_action(m, ls, k_pi)
            q = self.critic_net.apply({"params": state.critic}, batch.observations, a).min(0)
            return (alpha * logp - q).mean(), logp

        (a_loss, logp), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
        a_upd, actor_opt = self.opt.update(a_grad, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, a_upd)

        # temperature: drive the policy entropy toward the target
        entropy_gap = jax.lax.stop_gradient(logp + self.target_entropy).mean()

        def alpha_loss(la):
            return -la * entropy_gap

        if fixed:  # no temperature step: log_alpha and its optimiser state stay as initialised
            log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
        else:
            t_loss, t_grad = jax.value_and_grad(alpha_loss)(state.log_alpha)
            t_upd, alpha_opt = self.opt.update(t_grad, state.alpha_opt, state.log_alpha)
            log_alpha = optax.apply_updates(state.log_alpha, t_upd)

        target = optax.incremental_update(critic, state.target_critic, cfg.polyak)
        new = SACState(actor=actor, critic=critic, target_critic=target, log_alpha=log_alpha,
                       actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt,
                       updates=state.updates + 1)
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "alpha": alpha, "q_mean": q_mean,
                   "entropy": -logp.mean()}
        return new, metrics

    def _act_deterministic(self, actor_params, obs):
        mean, _ = self.actor_net.apply({"params": actor_params}, obs)
        return jnp.tanh(mean)


def to_env(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map a normalised action in [-1, 1] to the environment's [low, high]."""
    return low + (np.asarray(action) + 1.0) * 0.5 * (high - low)


def from_env(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return 2.0 * (np.asarray(action) - low) / (high - low) - 1.0


class SACPolicy:
    """A trained SAC actor as an evaluation policy: `deterministic` gives SAC-D (tanh of the mean),
    otherwise SAC-S (a fresh sample of the stochastic policy per step)."""

    def __init__(self, actor_params, obs_dim: int, action_dim: int, hidden: tuple[int, ...],
                 low: np.ndarray, high: np.ndarray, deterministic: bool, seed: int = 0, name: str = "sac"):
        self.net = Actor(tuple(hidden), action_dim)
        self.params = jax.tree_util.tree_map(jnp.asarray, actor_params)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.deterministic = deterministic
        self.name = name

        def _det(p, obs):
            mean, _ = self.net.apply({"params": p}, obs)
            return jnp.tanh(mean)

        def _sto(p, obs, key, t, index):  # row i's noise from its own key (gpdp.rows)
            mean, log_std = self.net.apply({"params": p}, obs)
            keys = row_keys(key, t, index)
            return jax.vmap(lambda m, s, k: sample_action(m[None], s[None], k)[0][0])(mean, log_std, keys)

        self._det, self._sto = jax.jit(_det), jax.jit(_sto)
        self.seed(seed)

    def seed(self, seed: int) -> None:
        self._key = jax.random.PRNGKey(seed)
        self._t = 0

    def act(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise GPDPError(f"{self.name} policy expects observations of shape (batch, {self.obs_dim}), "
                            f"got {tuple(obs.shape)}")
        if self.deterministic:
            a = in_rows(lambda x, index: self._det(self.params, x), obs)
        else:
            t = np.uint32(self._t)
            a = in_rows(lambda x, index: self._sto(self.params, x, self._key, t, index), obs)
            self._t += 1
        return to_env(a, self.low, self.high)

    @classmethod
    def load(cls, path: str | Path, deterministic: bool, seed: int = 0) -> SACPolicy:
        params, meta = load_params(path, "policy", kind=KIND)
        return cls(params, meta["obs_dim"], meta["action_dim"], tuple(meta["config"]["hidden"]),
                   np.asarray(meta["action_low"]), np.asarray(meta["action_high"]), deterministic, seed,
                   name="sac-d" if deterministic else "sac-s")


# ---------------------------------------------------------------------------------------------------
# Training loop with exact resume


class ReplayBuffer:
    """Preallocated numpy ring buffer of normalised transitions."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int):
        self.capacity = capacity
        self.observations = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.rewards = np.zeros((capacity,), np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), np.float32)
        self.terminations = np.zeros((capacity,), np.float32)
        self.position = 0
        self.size = 0

    def add(self, obs, action, reward, next_obs, terminated):
        i = self.position
        self.observations[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_observations[i] = next_obs
        self.terminations[i] = float(terminated)
        self.position = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> Batch:
        idx = rng.integers(0, self.size, size=batch_size)
        return Batch(self.observations[idx], self.actions[idx], self.rewards[idx],
                     self.next_observations[idx], self.terminations[idx])

    def save(self, path: Path) -> None:
        n = self.size
        arrays = {k: getattr(self, k)[:n] for k in ("observations", "actions", "rewards", "next_observations",
                                                      "terminations")}
        arrays["position"] = np.asarray(self.position)
        atomic_write(path, lambda f: np.savez(f, **arrays))

    def digest(self) -> str:
        """sha256 of the stored transitions and the write position (what a resumed run must find again)."""
        h = hashlib.sha256()
        n = self.size
        for k in ("observations", "actions", "rewards", "next_observations", "terminations"):
            h.update(np.ascontiguousarray(getattr(self, k)[:n]).tobytes())
        h.update(np.int64(self.position).tobytes())
        return h.hexdigest()

    def load(self, path: Path) -> None:
        try:
            with np.load(path, allow_pickle=False) as z:
                n = len(z["rewards"])
                if n > self.capacity:
                    raise CheckpointError(f"replay buffer {path} holds {n} transitions, more than the capacity")
                for k in ("observations", "actions", "rewards", "next_observations", "terminations"):
                    getattr(self, k)[:n] = z[k]
                self.position = int(z["position"])
                self.size = n
        except FileNotFoundError:
            raise CheckpointError(f"replay buffer not found: {path}") from None
        except (ValueError, OSError, KeyError) as exc:
            raise CheckpointError(f"cannot read replay buffer {path}: {type(exc).__name__}") from None


@dataclass
class _Loop:
    step: int = 0
    episode: int = 0
    episode_return: float = 0.0
    episode_length: int = 0


RESET_SEEDS = ("protocol", "authors")
# the authors' off_policy_training_walker2d.py and dataset_creation_walker2d.py: module-level seed = 2203 reaches
# every env.reset (training episodes here, dataset episodes in gpdp.collect)
AUTHORS_RESET_SEED = 2203


def behaviour_config(profile: str | None = None, *, alpha: float | str | None = None, reset_seeds: str | None = None,
                     warmup_steps: int | None = None, **fields) -> SACConfig:
    """The SACConfig of a behaviour agent: a profile's behaviour settings (default: recommended), each replaced by
    the one given (not None), then any other SACConfig fields. The one place a profile's alpha is resolved:
    'auto' becomes None, tuned toward the target entropy (`gpdp collect sac`, `gpdp.train_sac` and `gpdp sweep`
    all build their config here)."""
    from gpdp.profiles import behaviour_options

    unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(SACConfig)})
    if unknown:
        raise GPDPError(f"unknown SACConfig setting(s) {', '.join(unknown)}; see help(SACConfig)")
    settings = behaviour_options(profile, {"alpha": alpha, "reset_seeds": reset_seeds, "warmup_steps": warmup_steps})
    value = settings["alpha"]
    return SACConfig(alpha=None if value in ("auto", None) else float(value), reset_seeds=settings["reset_seeds"],
                     warmup_steps=int(settings["warmup_steps"]), **fields)


def check_sac_config(config: SACConfig) -> None:
    """Reject settings that would train something else than asked, before anything is written."""
    from gpdp.config import check_field_types, check_optimisation

    check_field_types(config)
    check_optimisation(config, "polyak")
    if not (math.isfinite(config.init_temperature) and config.init_temperature > 0):
        raise GPDPError(f"init_temperature must be a positive number, got {config.init_temperature}")
    if min(config.batch_size, config.buffer_size, config.total_steps, config.eval_every, config.eval_episodes,
           config.checkpoint_every, *config.hidden, 1) < 1 or not config.hidden:
        raise GPDPError("batch_size, buffer_size, total_steps, eval_every, eval_episodes, checkpoint_every and every "
                        "hidden width must be >= 1")
    if config.reset_seeds not in RESET_SEEDS:
        raise GPDPError(f"unknown reset seeds {config.reset_seeds!r}; choose one of {', '.join(RESET_SEEDS)}")
    if config.alpha is not None and not (np.isfinite(config.alpha) and config.alpha > 0):
        raise GPDPError(f"--alpha must be 'auto' or a positive number, got {config.alpha}")
    if config.warmup_steps < 0:
        raise GPDPError(f"--warmup-steps must be 0 or more, got {config.warmup_steps}")


def _episode_seed(seed: int, episode: int, reset_seeds: str = "protocol") -> int:
    if reset_seeds == "authors":
        return seed + AUTHORS_RESET_SEED
    return int(np.random.SeedSequence([seed, 1, episode]).generate_state(1)[0])


def replay_action_log(config: SACConfig, actions: np.ndarray, buffer: ReplayBuffer, low: np.ndarray,
                      high: np.ndarray, progress: bool | None = None) -> int:
    """Rebuild the replay buffer of a run from the actions it took, in order; returns the episodes completed.

    The environment is deterministic given the reset seed and the actions, so stepping the run's episodes again
    (reset with `_episode_seed`, then the logged actions) writes exactly the transitions the run stored. This is
    what makes a SAC checkpoint small enough to commit: the action log (steps x action_dim float32) instead of
    the buffer (about 40 floats per step). `train_sac` checks the rebuilt buffer against the digest in
    loop.json, so a different MuJoCo build that steps differently is an error, not a silently other run.
    """
    from tqdm.auto import tqdm

    env = make_env(config.env_id, seed=config.seed)
    episode = 0
    obs, _ = env.reset(seed=_episode_seed(config.seed, episode, config.reset_seeds))
    try:
        for a in tqdm(actions, desc="rebuilding replay buffer", unit="step", leave=False,
                      disable=(None if progress is None else not progress)):
            next_obs, reward, terminated, truncated, _ = env.step(to_env(a, low, high))
            buffer.add(obs, a, reward, next_obs, terminated)
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=_episode_seed(config.seed, episode, config.reset_seeds))
            else:
                obs = next_obs
    finally:
        env.close()
    return episode


def train_sac(config: SACConfig, out: str | Path, resume: bool = False, force: bool = False,
              progress: bool | None = None, stop_after: int | None = None, profile: str | None = None,
              log_chunk_steps: int = CHUNK_STEPS) -> dict:
    """Train SAC online; checkpoints into `out` and resumes exactly from the last checkpoint.

    `stop_after` stops the process after that many steps of this call (for tests of resume). SIGINT or SIGTERM
    stops it at the end of the episode in progress, after a checkpoint (at most one episode later: seconds), and
    raises `gpdp.Interrupted`; a second Ctrl-C aborts at once, from the last periodic checkpoint.
    Each periodic evaluation runs the deterministic policy twice: `eval_episodes` episodes from their own start
    states (the protocol's rule, seeds 10000 + step + ...) and one episode from the single start state that
    `reset_seeds="authors"` trains on (seed + 2203), the authors' test condition.
    `profile` (a name) is only recorded in history.json. Returns a summary dict. Writes: config.json,
    progress.csv, state.msgpack + loop.json + the action log in actions/ + replay.npz (the resumable checkpoint)
    and policy.msgpack/policy.json (the actor alone, for evaluation). replay.npz (about 40 floats per step) is the
    fast path of a resume; without it the buffer is rebuilt from the action log (`replay_action_log`), so
    state.msgpack + loop.json + actions/ alone (a few MB) carry a run to another checkout. The log is kept in
    append-only chunks of `log_chunk_steps` steps (`gpdp.agents.action_log`; a run keeps the chunk size it
    started with), and a run folder's single actions.npz of an older gpdp is read and, at the next checkpoint,
    replaced by the chunks.
    """
    from tqdm.auto import tqdm

    from gpdp.evaluation import evaluate

    out = output_folder(out, create=False)
    ckpt_file = out / "loop.json"
    if out.exists() and any(out.iterdir()) and not resume:
        if not force:
            raise GPDPError(f"{out} already holds a run; pass --resume to continue it or --force to start over")
    # a bad env id or a task SAC cannot act in stops here, before the run folder is made
    env = make_env(config.env_id, seed=config.seed)
    obs_dim = int(np.prod(env.observation_space.shape))
    action_dim = int(env.action_space.shape[0])
    low = env.action_space.low.astype(np.float32)
    high = env.action_space.high.astype(np.float32)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        env.close()
        raise GPDPError(f"{config.env_id} has unbounded actions; SAC here needs a bounded action space")
    output_folder(out)
    with training_lock(out):  # one trainer per run folder: a second one stops with an error

        agent = SAC(config, obs_dim, action_dim)
        root = jax.random.PRNGKey(config.seed)
        k_init, _, k_update = jax.random.split(root, 3)
        state = agent.init(k_init)
        buffer = ReplayBuffer(config.buffer_size, obs_dim, action_dim)
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, 2]))
        warm_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 3]))
        explore_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 4]))
        loop = _Loop()
        # every action taken, in order: replaying it rebuilds the buffer (replay_action_log)
        log = ActionLog(out, action_dim, config.total_steps, log_chunk_steps)

        config_dict = asdict(config)
        if resume and ckpt_file.exists():
            saved_cfg = read_json(out / "config.json", "run config")
            # a run saved before a field existed was trained with that field's default
            defaults = json.loads(json.dumps(asdict(SACConfig())))
            diff = {k: (saved_cfg.get(k, defaults[k]), v) for k, v in json.loads(json.dumps(config_dict)).items()
                    if k != "total_steps" and saved_cfg.get(k, defaults[k]) != v}
            if diff:
                raise CheckpointError(f"cannot resume {out}: configuration differs ({diff}) (saved, requested)")
            meta = read_json(ckpt_file, "loop state")
            template = serialization.to_state_dict(state)
            restored = tree_from_bytes((out / "state.msgpack").read_bytes(), out / "state.msgpack")
            state = serialization.from_state_dict(state, jax.tree_util.tree_map(jnp.asarray, restored))
            del template
            if params_hash(serialization.to_state_dict(state)) != meta["state_hash"]:
                raise CheckpointError(f"{out}/state.msgpack does not match its loop.json (corrupt checkpoint?)")
            steps = int(meta["step"])
            logged = log.load(meta, steps)  # the chunks loop.json names (checked), or an older gpdp's actions.npz
            digest = meta.get("buffer_digest")
            where = None
            if (out / "replay.npz").exists():
                buffer.load(out / "replay.npz")
                where = "replay.npz"
                if digest is not None and buffer.digest() != digest and logged:
                    # a replay.npz left from another checkpoint (e.g. an older local one under a newer committed
                    # checkpoint): the action log of this checkpoint rebuilds the right buffer
                    buffer, where = ReplayBuffer(config.buffer_size, obs_dim, action_dim), None
            if where is None:
                if not logged:
                    raise CheckpointError(f"cannot resume {out}: neither replay.npz nor an action log (actions/ "
                                          f"named in loop.json, or {LEGACY}) is there")
                replay_action_log(config, log.actions[:steps], buffer, low, high, progress)
                where = "the replay of the action log"
            if digest is not None and buffer.digest() != digest:
                raise CheckpointError(f"the replay buffer from {where} in {out} differs from the one checkpointed "
                                      "(corrupt file, or a MuJoCo build that steps differently)")
            if not logged:
                if buffer.size == steps and buffer.position == steps % buffer.capacity:
                    log.actions[:steps] = buffer.actions[:steps]  # checkpointed before the log existed, not wrapped
                else:
                    log.complete = False
            rng.bit_generator.state = meta["rng_state"]
            warm_rng.bit_generator.state = meta["warm_rng_state"]
            if "explore_rng_state" not in meta:
                raise CheckpointError(f"{out} was checkpointed by an older gpdp (no exploration-noise state); "
                                      "it cannot be resumed exactly: start over with --force")
            explore_rng.bit_generator.state = meta["explore_rng_state"]
            loop = _Loop(step=meta["step"], episode=meta["episode"])
        else:
            atomic_write_json(out / "config.json", {**config_dict, "obs_dim": obs_dim, "action_dim": action_dim})
            atomic_write_bytes(out / "progress.csv", b"")
        history = record_run_start(out, resumed=loop.step > 0,
                                   settings={"alpha": "auto" if config.alpha is None else config.alpha,
                                             "reset_seeds": config.reset_seeds, "warmup_steps": config.warmup_steps,
                                             "profile": profile}, step=loop.step)

        def checkpoint():
            sd = serialization.to_state_dict(state)
            atomic_write_bytes(out / "state.msgpack", tree_to_bytes(sd))
            buffer.save(out / "replay.npz")
            log_entry = log.save(loop.step)  # the new full chunks and the partial one (None: no complete log)
            record = {"step": loop.step, "episode": loop.episode, "state_hash": params_hash(sd),
                      "buffer_digest": buffer.digest(), "rng_state": rng.bit_generator.state,
                      "warm_rng_state": warm_rng.bit_generator.state,
                      "explore_rng_state": explore_rng.bit_generator.state}
            atomic_write_json(ckpt_file, record if log_entry is None else {**record, "action_log": log_entry})
            if log_entry is not None:
                log.remove_legacy()  # loop.json names the chunks now
            save_policy(out, state.actor, config, obs_dim, action_dim, low, high, loop.step, history)

        fields = ["step", "episode", "eval_return_mean", "eval_return_std", "eval_return_max", "train_return_mean",
                  "critic_loss", "actor_loss", "alpha", "q_mean", "entropy", "steps_per_s", "elapsed_s",
                  "eval_start_state_return"]
        progress_path = out / "progress.csv"
        if progress_path.stat().st_size == 0:
            with open(progress_path, "w", newline="") as f:
                csv.writer(f).writerow(fields)
        else:  # a run started before a column existed keeps its header
            drop_log_rows_after(progress_path, loop.step)
            with open(progress_path, newline="") as f:
                fields = next(csv.reader(f), fields)

        stop = GracefulStop("SAC training").__enter__()

        obs, _ = env.reset(seed=_episode_seed(config.seed, loop.episode, config.reset_seeds))
        act_params = state.actor
        next_checkpoint = (loop.step // config.checkpoint_every + 1) * config.checkpoint_every
        next_eval = (loop.step // config.eval_every + 1) * config.eval_every
        recent_returns: list[float] = []
        metrics: dict = {}
        t0 = time.perf_counter()
        t_mark, step_mark = t0, loop.step
        steps_this_call = 0
        t_speed, step_speed = None, None
        bar = tqdm(total=config.total_steps, initial=loop.step, desc="sac", unit="step", smoothing=0.05,
                   disable=(None if progress is None else not progress))
        try:
            while loop.step < config.total_steps:
                if loop.step < config.warmup_steps:
                    a = warm_rng.uniform(-1.0, 1.0, size=action_dim).astype(np.float32)
                else:
                    # act on the host with the actor from before the update dispatched last step: getting it
                    # waits for the update before that one only, and the last one runs while this step's action,
                    # environment step and batch are computed
                    host_params = jax.tree_util.tree_map(np.asarray, act_params)
                    noise = explore_rng.standard_normal(action_dim).astype(np.float32)
                    a = host_actor(host_params, obs[None].astype(np.float32), noise)[0].astype(np.float32)
                next_obs, reward, terminated, truncated, _ = env.step(to_env(a, low, high))
                buffer.add(obs, a, reward, next_obs, terminated)
                log.actions[loop.step] = a
                loop.episode_return += float(reward)
                loop.episode_length += 1
                loop.step += 1
                steps_this_call += 1
                act_params = state.actor
                if loop.step > config.warmup_steps:
                    batch = buffer.sample(rng, config.batch_size)
                    state, metrics = agent.update_at(state, batch, k_update, np.uint32(loop.step))
                episode_end = terminated or truncated
                if episode_end:
                    recent_returns.append(loop.episode_return)
                    loop.episode += 1
                    loop.episode_return, loop.episode_length = 0.0, 0
                    obs, _ = env.reset(seed=_episode_seed(config.seed, loop.episode, config.reset_seeds))
                    # a new episode starts with the current actor, so a run resumed from a checkpoint (taken at
                    # episode ends) acts exactly as the uninterrupted run
                    act_params = state.actor
                else:
                    obs = next_obs
                if loop.step >= next_eval or loop.step == config.total_steps:
                    next_eval += config.eval_every
                    policy = SACPolicy(state.actor, obs_dim, action_dim, config.hidden, low, high, deterministic=True)
                    rec = evaluate(policy, config.env_id, "normal", config.eval_episodes, seed=10_000 + loop.step,
                                   progress=False)
                    one = (evaluate(policy, config.env_id, "normal", 1, seed=config.seed, progress=False,
                                    episode_seeds="authors") if "eval_start_state_return" in fields else None)
                    now = time.perf_counter()
                    sps = (loop.step - step_mark) / max(now - t_mark, 1e-9)
                    t_mark, step_mark = now, loop.step
                    m = {k: float(v) for k, v in metrics.items()}
                    row = [loop.step, loop.episode, rec["average"], rec["std"], rec["maximum"],
                           float(np.mean(recent_returns)) if recent_returns else "",
                           m.get("critic_loss", ""), m.get("actor_loss", ""), m.get("alpha", ""), m.get("q_mean", ""),
                           m.get("entropy", ""), round(sps, 1), round(now - t0, 1)]
                    if one is not None:
                        row.append(one["average"])
                    with open(progress_path, "a", newline="") as f:
                        csv.writer(f).writerow(row)
                    recent_returns = []
                    bar.set_postfix(eval=f"{rec['average']:.0f}", sps=f"{sps:.0f}")
                if episode_end and (loop.step >= next_checkpoint or loop.step == config.total_steps):
                    next_checkpoint = (loop.step // config.checkpoint_every + 1) * config.checkpoint_every
                    checkpoint()
                bar.update(1)
                if loop.step == config.warmup_steps + 1000:  # throughput clock starts after warm-up + compilation
                    t_speed, step_speed = time.perf_counter(), loop.step
                if stop.requested and episode_end:
                    # SIGINT / SIGTERM: the episode in progress is finished, then checkpointed (checkpoints are
                    # taken at episode ends, where a resume acts exactly as the uninterrupted run): nothing is lost
                    if loop.step < config.total_steps:
                        checkpoint()
                    break
                if stop_after is not None and steps_this_call >= stop_after:
                    break
        finally:
            bar.close()
            stop.__exit__(None, None, None)
            env.close()
        if loop.step >= config.total_steps:
            checkpoint()
        done = loop.step >= config.total_steps
        if stop.requested and not done:
            raise Interrupted("SAC training", loop.step, config.total_steps, out, stop.first_signal)
        t_end = time.perf_counter()
        speed = ((loop.step - step_speed) / (t_end - t_speed) if step_speed is not None and loop.step > step_speed
                 else None)
        return {"step": loop.step, "done": done, "interrupted": False,
                "elapsed_s": t_end - t0, "steps_this_call": steps_this_call, "steps_per_s_after_warmup": speed}


def save_policy(directory: Path, actor_params, config: SACConfig, obs_dim: int, action_dim: int,
                low: np.ndarray, high: np.ndarray, step: int, history: dict | None = None) -> Path:
    """The actor alone (what acting needs); `provenance` is the save-time code, `run_history` the training's."""
    header = {"kind": KIND, "env_id": config.env_id, "obs_dim": obs_dim, "action_dim": action_dim,
              "action_low": np.asarray(low).tolist(), "action_high": np.asarray(high).tolist(),
              "config": asdict(config), "trained_steps": step, "provenance": provenance()}
    if history is not None:
        header["run_history"] = history
    return save_params(directory, "policy", jax.tree_util.tree_map(np.asarray, actor_params), header)
