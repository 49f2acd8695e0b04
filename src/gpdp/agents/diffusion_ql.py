"""Diffusion-QL (Wang, Hunt, Zhou, ICLR 2023): the paper's D-QL baseline, on our diffusion code.

Update order (one jitted function):
  1. critic: twin Q toward r + gamma (1 - terminated) min(Q'_1, Q'_2)(s', a'), a' sampled from the EMA
     actor through the whole reverse chain; gradient-norm clipping;
  2. actor: L = L_eps (eq. 4 of the GPDP paper, behaviour cloning) - eta * Q_k(s, a_pi) / mean|Q_j(s, a_pi)|,
     a_pi sampled through the whole N-step chain *with* gradients, (k, j) a random order of the twins
     (as in the original), Q from the critic just updated; gradient-norm clipping;
  3. EMA actor: every `ema_every` updates after `ema_start`, ema <- ema + (1 - ema_decay) (online - ema);
  4. target critic: Polyak step with rate `target_update_rate`.

Action selection (as in the original): `num_candidates` (50) samples from the EMA actor, scored by the
target critic's min Q; picked by softmax(Q) sampling (the original) or argmax (`selection="argmax"`).
Our reported numbers use softmax unless a results file says otherwise.

Deviations from the original code, on purpose: the reverse process is the GPDP paper's eq. 3 sampler
(shared with GPDP) rather than DDPM's posterior-mean form with x0 clipping; the schedule is the same VP
discretisation. Gradient-norm clipping uses max-norm 5.0 for actor and critic, the original's setting for
walker2d-medium-expert (`gn = 5.0`, its hyper-parameter table).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from gpdp import kernels
from gpdp.agents.base import DiffusionAgentConfig, agent_header, snapshot_saver
from gpdp.checkpoint import load_params, register_config_loader, save_params
from gpdp.data import OfflineDataset
from gpdp.diffusion import NoiseNet, epsilon_loss, make_schedule, sample
from gpdp.errors import CheckpointError, GPDPError
from gpdp.iql import TwinQ, soft_update
from gpdp.rows import in_rows, row_keys
from gpdp.training import Batch, run_training

KIND = "dql"
SELECTIONS = ("softmax", "argmax")


@dataclass(frozen=True)
class DQLConfig(DiffusionAgentConfig):
    """Diffusion-QL hyper-parameters (defaults: the original's walker2d-medium-expert settings)."""

    eta: float = 1.0
    """Weight of the normalised Q term in the actor loss (1.0 for Walker2d)."""
    ema_decay: float = 0.995
    """EMA decay of the target actor."""
    ema_every: int = 5
    """Update the EMA actor every this many updates."""
    ema_start: int = 1000
    """Copy the online actor into the EMA actor until this update."""
    grad_norm: float = 5.0
    """Max global gradient norm for actor and critic (original walker2d-medium-expert: 5.0); 0 disables."""
    num_candidates: int = 50
    """Candidate actions sampled per state when acting."""
    selection: str = "softmax"
    """How to pick among candidates: softmax (sample by softmax(Q), the original) or argmax."""

    def __post_init__(self):
        super().__post_init__()
        if self.selection not in SELECTIONS:
            raise GPDPError(f"unknown selection {self.selection!r}; choose one of {', '.join(SELECTIONS)}")
        if self.eta < 0 or self.grad_norm < 0:
            raise GPDPError(f"eta and grad_norm must be >= 0 (grad_norm 0: no clipping), got {self.eta}, "
                            f"{self.grad_norm}")
        if not 0.0 <= self.ema_decay <= 1.0:
            raise GPDPError(f"ema_decay must be in [0, 1], got {self.ema_decay}")
        if self.ema_every < 1 or self.ema_start < 0 or self.num_candidates < 1:
            raise GPDPError("ema_every and num_candidates must be >= 1, ema_start >= 0")


register_config_loader(KIND, lambda saved: asdict(DQLConfig.from_dict(saved)))


@struct.dataclass
class DQLState:
    actor: Any
    ema_actor: Any
    q: Any
    target_q: Any
    actor_opt: Any
    q_opt: Any
    step: jax.Array


class DQL:
    def __init__(self, config: DQLConfig, obs_dim: int, action_dim: int):
        config = config.resolved()  # 'auto' precision -> what it is on this machine
        self.config = config
        self.obs_dim, self.action_dim = obs_dim, action_dim
        kernels.prepare(config.matmul_precision)
        self.noise_net = NoiseNet(action_dim, tuple(config.hidden), config.activation, config.time_embed_dim,
                                  config.matmul_precision)
        self.q_net = TwinQ(tuple(config.hidden), config.activation, config.matmul_precision)
        self.schedule = make_schedule(config.schedule, config.num_diffusion_steps, config.beta_min, config.beta_max)
        clip = [optax.clip_by_global_norm(config.grad_norm)] if config.grad_norm > 0 else []
        self.opt = optax.chain(*clip, optax.adam(config.learning_rate))

    def init(self, key) -> DQLState:
        k1, k2 = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_dim))
        act = jnp.zeros((1, self.action_dim))
        actor = self.noise_net.init(k1, obs, act, jnp.zeros((1,), jnp.int32))["params"]
        q = self.q_net.init(k2, obs, act)["params"]
        copy = lambda t: jax.tree_util.tree_map(jnp.copy, t)
        return DQLState(actor=actor, ema_actor=copy(actor), q=q, target_q=copy(q), actor_opt=self.opt.init(actor),
                        q_opt=self.opt.init(q), step=jnp.zeros((), jnp.int32))

    def eps_fn(self, params):
        return lambda obs, a, step: self.noise_net.apply({"params": params}, obs, a, step)

    def sample_actions(self, params, obs, key, variance: str = "beta"):
        return sample(self.eps_fn(params), self.schedule, obs, key, self.action_dim, variance=variance)

    def update(self, state: DQLState, batch: Batch, key) -> tuple[DQLState, dict]:
        cfg = self.config
        k_next, k_bc, k_pi, k_coin = jax.random.split(key, 4)

        # 1. critic
        next_a = self.sample_actions(state.ema_actor, batch.next_observations, k_next)
        target_q = self.q_net.apply({"params": state.target_q}, batch.next_observations, next_a).min(axis=0)
        y = jax.lax.stop_gradient(batch.rewards + cfg.discount * (1.0 - batch.terminations) * target_q)

        def critic_loss(p):
            q = self.q_net.apply({"params": p}, batch.observations, batch.actions)
            return jnp.mean(jnp.sum((q - y[None]) ** 2, axis=0)), q

        (c_loss, q), g = jax.value_and_grad(critic_loss, has_aux=True)(state.q)
        upd, q_opt = self.opt.update(g, state.q_opt, state.q)
        q_params = optax.apply_updates(state.q, upd)

        # 2. actor: BC + normalised Q through the whole sampling chain
        coin = jax.random.bernoulli(k_coin)

        def actor_loss(p):
            bc = epsilon_loss(self.eps_fn(p), self.schedule, batch.observations, batch.actions, k_bc)
            a_pi = self.sample_actions(p, batch.observations, k_pi)
            q1, q2 = self.q_net.apply({"params": q_params}, batch.observations, a_pi)
            qa, qb = jnp.where(coin, q1, q2), jnp.where(coin, q2, q1)
            q_term = -qa.mean() / jax.lax.stop_gradient(jnp.abs(qb).mean())
            return bc + cfg.eta * q_term, (bc, q_term)

        (a_loss, (bc_loss, q_term)), g = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
        upd, actor_opt = self.opt.update(g, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, upd)

        # 3. EMA actor: a copy until ema_start, then every ema_every updates
        step = state.step + 1
        ema_step = soft_update(state.ema_actor, actor, 1.0 - cfg.ema_decay)
        do_ema = (step % cfg.ema_every) == 0
        ema = jax.tree_util.tree_map(
            lambda copy, e, old: jnp.where(step < cfg.ema_start, copy, jnp.where(do_ema, e, old)),
            actor, ema_step, state.ema_actor)

        # 4. target critic
        target = soft_update(state.target_q, q_params, cfg.target_update_rate)
        new = DQLState(actor=actor, ema_actor=ema, q=q_params, target_q=target, actor_opt=actor_opt, q_opt=q_opt,
                       step=step)
        return new, {"critic_loss": c_loss, "actor_loss": a_loss, "bc_loss": bc_loss, "q_loss": q_term,
                     "q_mean": q.mean()}


def acting_params(state: DQLState) -> dict:
    """What a saved Diffusion-QL agent keeps: the EMA actor and the target critic that scores its candidates."""
    return {"ema_actor": state.ema_actor, "target_q": state.target_q}


def train_dql(config: DQLConfig, dataset: OfflineDataset, out: str | Path, steps: int, seed: int = 0,
              resume: bool = False, force: bool = False, progress: bool | None = None,
              updates_per_dispatch: int = 100, checkpoint_every: int = 50_000, log_every: int = 5_000,
              stop_after: int | None = None, dataset_path: str | None = None,
              snapshot_every: int | None = None, profile: str | None = None) -> dict:
    obs_dim, action_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    agent = DQL(config, obs_dim, action_dim)
    config = agent.config  # the precision resolved, as the run records it
    upd = min(updates_per_dispatch, steps)
    log_every = max(upd, (log_every // upd) * upd)
    checkpoint_every = max(upd, (checkpoint_every // upd) * upd)
    res = run_training(name=KIND, config=config, out=Path(out), dataset=dataset,
                       init_state=agent.init(jax.random.PRNGKey(seed)), update=agent.update, total_steps=steps,
                       batch_size=config.batch_size, updates_per_dispatch=upd, checkpoint_every=checkpoint_every,
                       log_every=log_every, seed=seed, resume=resume, force=force, progress=progress,
                       stop_after=stop_after,
                       extra_config={"seed": seed, "steps": steps, "dataset_hash": dataset.content_hash(),
                                     "updates_per_dispatch": upd},
                       snapshot_every=snapshot_every,
                       on_snapshot=snapshot_saver(KIND, config, dataset, Path(out), seed, dataset_path, acting_params))
    if not res["done"]:
        return {k: v for k, v in res.items() if k != "state"}
    header = agent_header(KIND, config, dataset, res["step"], seed, dataset_path, res["history"])
    header["profile"] = profile
    save_params(Path(out), "agent", jax.device_get(acting_params(res["state"])), header)
    return {k: v for k, v in res.items() if k != "state"}


class DQLPolicy:
    """EMA actor + target critic: sample `num_candidates` actions per state, pick by softmax(Q) or argmax."""

    def __init__(self, agent: DQL, params: dict, low, high, seed: int = 0):
        self.agent = agent
        self.config = agent.config
        self.obs_dim, self.action_dim = agent.obs_dim, agent.action_dim
        self.params = jax.tree_util.tree_map(jnp.asarray, params)
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.selection = agent.config.selection
        self.sampler_variance = sampler_variance = agent.config.sampler_variance
        m = agent.config.num_candidates
        argmax = self.selection == "argmax"

        def act(params, obs, key, t, index):
            # row i's candidates and pick from its own key (gpdp.rows): candidate j of row i samples with
            # fold_in(k_sample_i, j)
            k_sample, k_pick = jax.vmap(jax.random.split, out_axes=1)(row_keys(key, t, index))
            b = obs.shape[0]
            rep = jnp.repeat(obs, m, axis=0)
            cand = jax.vmap(lambda k: jax.vmap(lambda j: jax.random.fold_in(k, j))(jnp.arange(m)))(k_sample)
            acts = agent.sample_actions(params["ema_actor"], rep, cand.reshape(b * m, -1), sampler_variance)
            q = agent.q_net.apply({"params": params["target_q"]}, rep, acts).min(axis=0).reshape(b, m)
            idx = (jnp.argmax(q, axis=1) if argmax
                   else jax.vmap(lambda k, row: jax.random.categorical(k, row))(k_pick, q))
            return acts.reshape(b, m, -1)[jnp.arange(b), idx]

        self._act = jax.jit(act)
        self.seed(seed)

    def seed(self, seed: int) -> None:
        self._key = jax.random.PRNGKey(seed)
        self._t = 0

    def act(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise GPDPError(f"D-QL policy expects observations of shape (batch, {self.obs_dim}), "
                            f"got {tuple(obs.shape)}")
        t = np.uint32(self._t)
        a = in_rows(lambda x, index: self._act(self.params, x, self._key, t, index), obs)
        self._t += 1
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)

    def sampler_settings(self) -> dict:
        """The sampling options in effect, for results records."""
        return {"selection": self.selection, "sampler_variance": self.sampler_variance}

    @classmethod
    def load(cls, path: str | Path, seed: int = 0, selection: str | None = None,
             sampler_variance: str | None = None) -> DQLPolicy:
        """`selection` / `sampler_variance` override the checkpoint's (None keeps them)."""
        params, meta = load_params(path, "agent", kind=KIND)
        config = DQLConfig.from_dict(meta["config"])
        config = replace(config, **{k: v for k, v in (("selection", selection), ("sampler_variance", sampler_variance))
                                    if v is not None})
        agent = DQL(config, meta["obs_dim"], meta["action_dim"])
        template = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
        exp = jax.tree_util.tree_map(lambda x: tuple(x.shape), {"ema_actor": template.ema_actor,
                                                                 "target_q": template.target_q})
        got = jax.tree_util.tree_map(lambda x: tuple(np.shape(x)), params)
        if exp != got:
            raise CheckpointError(f"checkpoint {path} does not match its configuration (network shapes differ)")
        return cls(agent, params, meta["action_low"], meta["action_high"], seed)
