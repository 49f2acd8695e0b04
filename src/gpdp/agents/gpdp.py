"""Gaussian Process Diffusion Policy (Horprasert et al., IEEE SSP 2025): the whole algorithm in one file.

Training (`update`, one jitted function for all networks):
  1. diffusion policy: epsilon loss on dataset actions (eq. 4), behaviour cloning;
  2. IQL value: expectile regression of min target-Q(s, a) on V(s) (eq. 13);
  3. IQL critic: twin Q toward r + gamma (1 - terminated) V(s') (eq. 12), with the V just updated;
  4. target critic: Polyak step, rate `target_update_rate` (eta).
The policy never sees Q during training: policy improvement comes from the guidance.

Guidance (`fit_guidance`): the dataset's best episode (first `gp_points` states; `gp_episodes=K`: the first
`gp_points` states of each of the K best episodes); for each state draw `num_action_samples` actions from the
unguided policy and keep the argmax of min(Q1, Q2) ("altered observations", eq. 11); fit an exact GP state ->
action on them (eqs. 7-10), or with `gp_inducing=M` a sparse one (Titsias' SGPR, gpdp.gp.SparseGP).

Acting (`GPDPPolicy.act`): the reverse process of eq. 6, where every step's mean becomes
    mu_theta - Sigma_theta Sigma_omega^-1 (mu_theta - mu_omega),  Sigma_theta = beta_i I,
    Sigma_omega = max(GP variance, beta_i) I  (the clamp keeps the step from overshooting mu_omega),
i.e. mu = (1 - w) mu_theta + w mu_omega with w = beta_i / max(var, beta_i). Far from the GP's data
mu_omega -> 0 and var -> sigma_p^2, so w -> beta_i / sigma_p^2 (docs/protocol.md): the policy is
pulled toward the zero action with that weight. `guidance_mode="confidence"` multiplies w by the GP's
confidence 1 - var / sigma_p^2, which makes the far-field fall-back to the plain diffusion policy exact.
"""

from __future__ import annotations

import time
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
from gpdp.checkpoint import atomic_write, load_params, provenance, register_config_loader, save_params
from gpdp.data import OfflineDataset
from gpdp.diffusion import NoiseNet, Schedule, epsilon_loss, make_schedule, sample, step_variances
from gpdp.errors import CheckpointError, GPDPError
from gpdp.gp import ExactGP, GPHyperparameters, SparseGP
from gpdp.iql import TwinQ, ValueNet, bellman_target, expectile_loss, soft_update
from gpdp.rows import in_rows, row_keys
from gpdp.training import Batch, action_bounds, normalise_actions, run_training

KIND = "gpdp"
GUIDANCE_MODES = ("eq6", "confidence")
GUIDANCE_VARIANCES = ("step", "beta")
GP_TARGETS = ("altered", "dataset")


@dataclass(frozen=True)
class GPDPConfig(DiffusionAgentConfig):
    """GPDP hyper-parameters; defaults are the paper's (docs/protocol.md)."""

    expectile: float = 0.7
    """IQL expectile tau."""
    gp_points: int = 1000
    """Maximum GP training states (the first ones of the best episode)."""
    num_action_samples: int = 10
    """M, unguided samples per GP state for the altered observations (eq. 11)."""
    gp_targets: str = "altered"
    """GP targets: altered (argmax-Q samples, the paper) or dataset (raw best-episode actions, the public code)."""
    gp_candidate_variance: str = "beta"
    """Noise of the unguided samples that eq. 11 picks the argmax-Q action from: beta (beta_i, eq. 3: diverse
    candidates) or posterior (the smaller DDPM posterior variance)."""
    gp_episodes: int = 1
    """GP training data from the K highest-return episodes (the paper: 1, the best one); the first gp_points
    states of each, all of them, so K * gp_points states in all."""
    gp_inducing: int = 0
    """Inducing points of a sparse GP (Titsias' collapsed bound, k-means centres of the GP's states); 0: the
    exact GP (cubic in the number of states: use a sparse one beyond a few thousand)."""
    gp_ard: bool = False
    """One lengthscale per state dimension instead of one shared lengthscale."""
    gp_standardize: bool = True
    """Standardise GP inputs with the dataset's state mean/std (Walker2d's state dims differ in scale)."""
    gp_max_iter: int = 200
    """L-BFGS iterations for the GP hyper-parameters."""
    guidance_mode: str = "eq6"
    """eq6 (the paper) or confidence (weight by 1 - var / sigma_p^2: exact fall-back far from the data)."""
    gp_signal_variance: str = "4"
    """GP signal variance sigma_p^2: fit (eq. 10) or a fixed positive number (the authors' code and the
    recommended profile: 4, sigma_p = 2)."""
    guide_last_step: bool = False
    """Guide the noise-free last reverse step too, with beta_1 (eq. 6 read with Sigma_theta = beta_i there)."""
    clip_guided_mean: bool = False
    """Clip the GP mean and every guided mean to [-1, 1] before the step's noise (the authors' sampler)."""
    guidance_variance: str = "step"
    """Sigma_theta in eq. 6's weight: step (the variance of the noise the step adds, beta_i or the posterior
    one, per sampler_variance) or beta (beta_i whatever the sampler adds)."""
    terminal_mask: bool = True
    """Mask terminal transitions in the IQL target (eq. 12); false reproduces a defect of the authors' code."""
    target_network: bool = True
    """Separate Polyak target critic; false uses the online critic (a defect of the authors' code)."""

    def __post_init__(self):
        super().__post_init__()
        if self.gp_candidate_variance not in ("beta", "posterior"):
            raise GPDPError(f"unknown gp candidate variance {self.gp_candidate_variance!r}; choose beta or posterior")
        if self.guidance_variance not in GUIDANCE_VARIANCES:
            raise GPDPError(f"unknown guidance variance {self.guidance_variance!r}; choose one of "
                            f"{', '.join(GUIDANCE_VARIANCES)}")
        _ = self.fixed_signal_variance  # raises on a value that is neither 'fit' nor positive
        if self.guidance_mode not in GUIDANCE_MODES:
            raise GPDPError(f"unknown guidance mode {self.guidance_mode!r}; choose one of {', '.join(GUIDANCE_MODES)}")
        if self.gp_targets not in GP_TARGETS:
            raise GPDPError(f"unknown gp targets {self.gp_targets!r}; choose one of {', '.join(GP_TARGETS)}")
        if not 0.0 < self.expectile < 1.0:
            raise GPDPError("expectile must be in (0, 1)")
        if self.gp_points < 1 or self.num_action_samples < 1 or self.gp_episodes < 1:
            raise GPDPError("gp_points, gp_episodes and num_action_samples must be >= 1")
        if self.gp_inducing < 0:
            raise GPDPError("gp_inducing must be >= 0 (0: the exact GP)")
        if self.gp_max_iter < 1:
            raise GPDPError("gp_max_iter must be >= 1")

    @property
    def fixed_signal_variance(self) -> float | None:
        """sigma_p^2 to hold fixed while fitting the GP, or None to fit it."""
        if self.gp_signal_variance == "fit":
            return None
        try:
            value = float(self.gp_signal_variance)
        except ValueError:
            value = float("nan")
        if not (np.isfinite(value) and value > 0):
            raise GPDPError(f"gp signal variance must be 'fit' or a positive number, got {self.gp_signal_variance!r}")
        return value


register_config_loader(KIND, lambda saved: asdict(GPDPConfig.from_dict(saved)))

# Options that act only after training (the GP fit and the guided sampler): a run may be resumed with others.
GUIDANCE_FIELDS = ("gp_points", "gp_episodes", "gp_inducing", "num_action_samples", "gp_targets", "gp_ard",
                   "gp_standardize", "gp_max_iter",
                   "guidance_mode", "gp_signal_variance", "gp_candidate_variance", "guide_last_step",
                   "clip_guided_mean", "guidance_variance", "sampler_variance")
# The options that only change how a trained agent samples (no refit needed): evaluation may override them.
SAMPLER_FIELDS = ("guidance_mode", "guide_last_step", "clip_guided_mean", "guidance_variance", "sampler_variance")


@struct.dataclass
class GPDPState:
    noise: Any
    q: Any
    target_q: Any
    v: Any
    noise_opt: Any
    q_opt: Any
    v_opt: Any


class GPDP:
    """Networks, schedule and the pure update for one configuration and environment."""

    def __init__(self, config: GPDPConfig, obs_dim: int, action_dim: int):
        config = config.resolved()  # 'auto' precision -> what it is on this machine
        self.config = config
        self.obs_dim, self.action_dim = obs_dim, action_dim
        kernels.prepare(config.matmul_precision)
        self.noise_net = NoiseNet(action_dim, tuple(config.hidden), config.activation, config.time_embed_dim,
                                  config.matmul_precision)
        self.q_net = TwinQ(tuple(config.hidden), config.activation, config.matmul_precision)
        self.v_net = ValueNet(tuple(config.hidden), config.activation, config.matmul_precision)
        self.schedule: Schedule = make_schedule(config.schedule, config.num_diffusion_steps, config.beta_min,
                                                config.beta_max)
        self.opt = optax.adam(config.learning_rate)

    def init(self, key) -> GPDPState:
        k1, k2, k3 = jax.random.split(key, 3)
        obs = jnp.zeros((1, self.obs_dim))
        act = jnp.zeros((1, self.action_dim))
        noise = self.noise_net.init(k1, obs, act, jnp.zeros((1,), jnp.int32))["params"]
        q = self.q_net.init(k2, obs, act)["params"]
        v = self.v_net.init(k3, obs)["params"]
        return GPDPState(noise=noise, q=q, target_q=jax.tree_util.tree_map(jnp.copy, q), v=v,
                         noise_opt=self.opt.init(noise), q_opt=self.opt.init(q), v_opt=self.opt.init(v))

    def eps_fn(self, noise_params):
        return lambda obs, a, step: self.noise_net.apply({"params": noise_params}, obs, a, step)

    def update(self, state: GPDPState, batch: Batch, key) -> tuple[GPDPState, dict]:
        cfg = self.config

        # 1. diffusion policy, eq. 4
        def policy_loss(p):
            return epsilon_loss(self.eps_fn(p), self.schedule, batch.observations, batch.actions, key)

        eps_loss, g = jax.value_and_grad(policy_loss)(state.noise)
        upd, noise_opt = self.opt.update(g, state.noise_opt, state.noise)
        noise = optax.apply_updates(state.noise, upd)

        # 2. value by expectile regression on the target critic, eq. 13
        target_params = state.target_q if cfg.target_network else state.q
        q_target_sa = self.q_net.apply({"params": target_params}, batch.observations, batch.actions).min(axis=0)

        def v_loss_fn(p):
            v = self.v_net.apply({"params": p}, batch.observations)
            return expectile_loss(q_target_sa - v, cfg.expectile), v

        (v_loss, v), g = jax.value_and_grad(v_loss_fn, has_aux=True)(state.v)
        upd, v_opt = self.opt.update(g, state.v_opt, state.v)
        v_params = optax.apply_updates(state.v, upd)

        # 3. twin Q toward r + gamma (1 - terminated) V(s'), eq. 12
        terminations = batch.terminations if cfg.terminal_mask else jnp.zeros_like(batch.terminations)
        target = bellman_target(self.v_net, v_params, batch.rewards, batch.next_observations, terminations,
                                cfg.discount)

        def q_loss_fn(p):
            q = self.q_net.apply({"params": p}, batch.observations, batch.actions)
            return jnp.mean(jnp.sum((q - target[None]) ** 2, axis=0)), q

        (q_loss, q), g = jax.value_and_grad(q_loss_fn, has_aux=True)(state.q)
        upd, q_opt = self.opt.update(g, state.q_opt, state.q)
        q_params = optax.apply_updates(state.q, upd)

        # 4. target critic
        target_q = soft_update(state.target_q, q_params, cfg.target_update_rate)
        new = GPDPState(noise=noise, q=q_params, target_q=target_q, v=v_params, noise_opt=noise_opt, q_opt=q_opt,
                        v_opt=v_opt)
        return new, {"eps_loss": eps_loss, "v_loss": v_loss, "q_loss": q_loss, "q_mean": q.mean(),
                     "v_mean": v.mean()}

    def sample_unguided(self, noise_params, obs, key, variance: str = "beta"):
        """The plain diffusion policy (eq. 3) with the given per-step noise (`step_variances`)."""
        return sample(self.eps_fn(noise_params), self.schedule, obs, key, self.action_dim, variance=variance)

    def q_min(self, q_params, obs, actions):
        return self.q_net.apply({"params": q_params}, obs, actions).min(axis=0)


# ---------------------------------------------------------------------------------------------------
# Guidance


@dataclass
class Guidance:
    """The fitted GP and how its inputs are standardised."""

    gp: ExactGP | SparseGP
    state_mean: np.ndarray  # (obs_dim,)
    state_std: np.ndarray  # (obs_dim,)
    targets: str
    episode_index: int
    episode_return: float
    fit_seconds: float
    signal_variance_source: str = "fit"  # "fit" or the fixed value as given
    standardized: bool = True
    candidate_variance: str = "beta"  # the noise of eq. 11's candidates (files before it was an option: beta)
    episodes: int = 1  # how many of the best episodes the GP's states come from

    @property
    def sparse(self) -> bool:
        return isinstance(self.gp, SparseGP)

    @property
    def num_data(self) -> int:
        return self.gp.num_data if self.sparse else len(self.gp.x)

    def save(self, path: Path) -> None:
        hp = self.gp.hyper
        if self.sparse:  # the predictive factors: a 50k-state GP is not refactorised on load
            gp_arrays = {"gp_kind": np.frombuffer(b"sparse", np.uint8), "z": self.gp.x, "alpha": self.gp.alpha,
                         "chol_inv": self.gp.chol_inv, "jitter": np.asarray(self.gp.jitter),
                         "bound_nll": np.asarray(self.gp.nll), "num_data": np.asarray(self.gp.num_data)}
        else:
            gp_arrays = {"x": self.gp.x, "y": self.gp.y}
        arrays = {**gp_arrays, "episodes": np.asarray(self.episodes), "noise_variance": np.asarray(hp.noise_variance),
                  "signal_variance": np.asarray(hp.signal_variance), "lengthscale": np.asarray(hp.lengthscale),
                  "state_mean": self.state_mean, "state_std": self.state_std,
                  "episode_index": np.asarray(self.episode_index), "episode_return": np.asarray(self.episode_return),
                  "targets": np.frombuffer(self.targets.encode(), np.uint8),
                  "fit_seconds": np.asarray(self.fit_seconds),
                  "signal_variance_source": np.frombuffer(self.signal_variance_source.encode(), np.uint8),
                  "standardized": np.asarray(self.standardized),
                  "candidate_variance": np.frombuffer(self.candidate_variance.encode(), np.uint8)}
        atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path: Path) -> Guidance:
        try:
            with np.load(path, allow_pickle=False) as z:
                hp = GPHyperparameters(float(z["noise_variance"]), float(z["signal_variance"]),
                                       np.asarray(z["lengthscale"]))
                if "gp_kind" in z and z["gp_kind"].tobytes() == b"sparse":
                    gp = SparseGP.from_factors(z["z"], z["alpha"], z["chol_inv"], hp, float(z["jitter"]),
                                               float(z["bound_nll"]), int(z["num_data"]))
                else:
                    gp = ExactGP.from_hyperparameters(z["x"], z["y"], hp)
                episodes = int(z["episodes"]) if "episodes" in z else 1
                source = z["signal_variance_source"].tobytes().decode() if "signal_variance_source" in z else "fit"
                standardized = bool(z["standardized"]) if "standardized" in z else bool(np.any(z["state_std"] != 1))
                candidates = z["candidate_variance"].tobytes().decode() if "candidate_variance" in z else "beta"
                return cls(gp, z["state_mean"], z["state_std"], z["targets"].tobytes().decode(),
                           int(z["episode_index"]), float(z["episode_return"]), float(z["fit_seconds"]), source,
                           standardized, candidates, episodes)
        except FileNotFoundError:
            folder = Path(path).parent
            raise CheckpointError(f"guidance file not found: {path} (a run's snapshots and an unfinished run have "
                                  f"none: fit it with `gpdp train gpdp --refit-guidance --dataset DATASET --out "
                                  f"{folder}`, or evaluate the unguided policy as diffusion:{folder})") from None
        except (KeyError, ValueError, OSError) as exc:
            raise CheckpointError(f"cannot read guidance {path}: {type(exc).__name__}: {exc}") from None

    def summary(self) -> dict:
        sparse = {"inducing": int(len(self.gp.x)), "bound_nll": self.gp.nll} if self.sparse else {"inducing": 0}
        return {"points": int(self.num_data), "episodes": int(self.episodes), **sparse, "targets": self.targets,
                "signal_variance_source":
                self.signal_variance_source, "standardized_inputs": self.standardized,
                "candidate_variance": self.candidate_variance,
                "episode_index": self.episode_index,
                "episode_return": self.episode_return, "nll": self.gp.nll, "jitter": self.gp.jitter,
                "fit_seconds": round(self.fit_seconds, 2), **self.gp.hyper.to_dict()}


def state_statistics(ds: OfflineDataset) -> tuple[np.ndarray, np.ndarray]:
    mean = ds.observations.mean(axis=0).astype(np.float64)
    std = ds.observations.std(axis=0).astype(np.float64)
    std = np.where(std > 1e-6, std, 1.0)  # a constant state dimension is left unscaled
    return mean, std


def altered_actions(agent: GPDP, params: dict, states: np.ndarray, num_samples: int, key) -> np.ndarray:
    """Eq. 11: for each state, the argmax over `num_samples` unguided samples of min(Q1, Q2)."""

    @jax.jit
    def pick(noise_params, q_params, obs, key):
        n = obs.shape[0]
        rep = jnp.repeat(obs, num_samples, axis=0)
        acts = agent.sample_unguided(noise_params, rep, key, agent.config.gp_candidate_variance)
        q = agent.q_min(q_params, rep, acts).reshape(n, num_samples)
        best = jnp.argmax(q, axis=1)
        return acts.reshape(n, num_samples, -1)[jnp.arange(n), best]

    return np.asarray(pick(params["noise"], params["q"], jnp.asarray(states, jnp.float32), key))


def fit_guidance(agent: GPDP, params: dict, ds: OfflineDataset, key) -> Guidance:
    cfg = agent.config
    t0 = time.perf_counter()
    episodes = guidance_episodes(ds, cfg.gp_episodes)
    best = episodes[0]
    states = np.concatenate([e.observations[: cfg.gp_points] for e in episodes]).astype(np.float64)
    if cfg.gp_targets == "altered":
        targets = altered_actions(agent, params, states, cfg.num_action_samples, key)
    else:
        targets = normalise_actions(np.concatenate([e.actions[: cfg.gp_points] for e in episodes]),
                                    *action_bounds(ds))
    if cfg.gp_standardize:
        mean, std = state_statistics(ds)
    else:
        mean, std = np.zeros(ds.observations.shape[1]), np.ones(ds.observations.shape[1])
    inputs = (states - mean) / std
    if cfg.gp_inducing:
        kmeans_seed = int(jax.random.randint(jax.random.fold_in(key, 1), (), 0, 2**31 - 1))
        gp = SparseGP.fit(inputs, targets, cfg.gp_inducing, ard=cfg.gp_ard, max_iter=cfg.gp_max_iter,
                          signal_variance=cfg.fixed_signal_variance, seed=kmeans_seed)
    else:
        gp = ExactGP.fit(inputs, targets, ard=cfg.gp_ard, max_iter=cfg.gp_max_iter,
                         signal_variance=cfg.fixed_signal_variance)
    return Guidance(gp, mean, std, cfg.gp_targets, best.index, best.total_return, time.perf_counter() - t0,
                    cfg.gp_signal_variance, cfg.gp_standardize, cfg.gp_candidate_variance, len(episodes))


def guidance_episodes(ds: OfflineDataset, k: int) -> list:
    """The k best episodes the guidance is fitted on, with the error naming the option."""
    if k > ds.num_episodes:
        raise GPDPError(f"--gp-episodes {k} is more than the dataset's {ds.num_episodes} episodes")
    return ds.best_episodes(k)


# ---------------------------------------------------------------------------------------------------
# Training entry point


def acting_params(state: GPDPState) -> dict:
    """What a saved GPDP agent keeps: the noise network, the critic (for eq. 11's argmax) and V."""
    return {"noise": state.noise, "q": state.q, "v": state.v}


def train_gpdp(config: GPDPConfig, dataset: OfflineDataset, out: str | Path, steps: int, seed: int = 0,
               resume: bool = False, force: bool = False, progress: bool | None = None,
               updates_per_dispatch: int = 500, checkpoint_every: int = 50_000, log_every: int = 5_000,
               stop_after: int | None = None, dataset_path: str | None = None,
               snapshot_every: int | None = None, profile: str | None = None) -> dict:
    """Train GPDP for `steps` updates into `out`, then fit its guidance; `profile` is recorded in the header."""
    obs_dim, action_dim = dataset.observations.shape[1], dataset.actions.shape[1]
    agent = GPDP(config, obs_dim, action_dim)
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
                       on_snapshot=snapshot_saver(KIND, config, dataset, Path(out), seed, dataset_path, acting_params),
                       resume_ignore=GUIDANCE_FIELDS)
    if not res["done"]:
        return {k: v for k, v in res.items() if k != "state"}
    params = acting_params(res["state"])
    guidance = fit_guidance(agent, params, dataset, jax.random.fold_in(jax.random.PRNGKey(seed), 2))
    out = Path(out)
    guidance.save(out / "guidance.npz")
    header = agent_header(KIND, config, dataset, res["step"], seed, dataset_path, res["history"])
    header["guidance"] = guidance.summary()
    header["profile"] = profile
    save_params(out, "agent", jax.device_get(params), header)
    return {k: v for k, v in res.items() if k != "state"} | {"guidance": guidance.summary()}


def refit_guidance(out: str | Path, dataset: OfflineDataset, overrides: dict | GPDPConfig, seed: int | None = None,
                   profile: str | None = None) -> dict:
    """Refit the GP guidance of a finished run with other guidance options; the networks are unchanged.

    `overrides`: GPDPConfig fields to change (guidance and sampling ones), or a whole GPDPConfig. `seed` keys
    eq. 11's random candidates; None uses the run's training seed, as the fit at the end of training does."""
    out = Path(out)
    params, meta = load_params(out, "agent", kind=KIND)
    seed = int(meta.get("seed") or 0) if seed is None else seed
    trained = GPDPConfig.from_dict(meta["config"])
    config = overrides if isinstance(overrides, GPDPConfig) else replace(trained, **overrides)
    net_fields = ("num_diffusion_steps", "schedule", "beta_min", "beta_max", "hidden", "activation", "time_embed_dim",
                  "terminal_mask", "target_network")
    diff = {f: (getattr(trained, f), getattr(config, f)) for f in net_fields
            if getattr(trained, f) != getattr(config, f)}
    if diff:
        raise CheckpointError(f"--refit-guidance cannot change the networks: {diff} (trained, requested)")
    if meta.get("dataset_hash") and meta["dataset_hash"] != dataset.content_hash():
        raise CheckpointError(f"{out} was trained on dataset {meta['dataset_hash'][:12]}, not "
                              f"{dataset.content_hash()[:12]}")
    agent = GPDP(config, meta["obs_dim"], meta["action_dim"])
    guidance = fit_guidance(agent, params, dataset, jax.random.fold_in(jax.random.PRNGKey(seed), 2))
    guidance.save(out / "guidance.npz")
    meta = {k: v for k, v in meta.items() if k not in ("format", "params_hash")}
    meta["config"] = asdict(config)
    meta["guidance"] = guidance.summary()
    meta["provenance"] = provenance()
    meta["guidance_profile"] = profile
    save_params(out, "agent", params, meta)
    return {"guidance": guidance.summary()}


# ---------------------------------------------------------------------------------------------------
# Acting


def guidance_weight(var: jax.Array, beta: jax.Array, signal_variance: float, mode: str) -> jax.Array:
    """Sigma_theta Sigma_omega^-1 with Sigma_omega clamped to >= Sigma_theta: (batch,) in (0, 1]."""
    w = beta / jnp.maximum(var, beta)
    if mode == "confidence":
        w = w * jnp.clip(1.0 - var / signal_variance, 0.0, 1.0)
    return w


def guidance_term(mu_theta: jax.Array, mu_omega: jax.Array, var: jax.Array, beta, signal_variance: float,
                  mode: str = "eq6") -> jax.Array:
    """Eq. 6's shift of the reverse mean: -Sigma_theta Sigma_omega^-1 (mu_theta - mu_omega), (batch, d)."""
    return -guidance_weight(var, beta, signal_variance, mode)[:, None] * (mu_theta - mu_omega)


def guidance_variances(schedule: Schedule, config: GPDPConfig) -> jax.Array:
    """Sigma_theta of eq. 6 for each reverse step (index i - 1), (N,).

    `guidance_variance="step"`: the variance of the noise that step adds (beta_i, or DDPM's posterior variance
    with `sampler_variance="posterior"`); "beta": beta_i whatever the sampler adds (what the guided sampler did
    before the sampler variance became an option). Index 0, the noise-free last step, is only used with
    `guide_last_step`, and then with beta_1."""
    if config.guidance_variance == "beta":
        return schedule.betas
    return step_variances(schedule, config.sampler_variance).at[0].set(schedule.betas[0])


class GPDPPolicy:
    """A trained GPDP agent as a batched policy: `act(obs (batch, obs_dim)) -> actions (batch, action_dim)`.

    With `guidance=None` it is the plain diffusion policy (the ablation). How it samples (the SAMPLER_FIELDS
    of `agent.config`: guidance mode, last-step guidance, per-step clipping, the variances) comes from the
    agent's configuration; `GPDPPolicy.load` can override those fields.
    """

    def __init__(self, agent: GPDP, params: dict, guidance: Guidance | None, low, high, seed: int = 0):
        self.agent = agent
        cfg = agent.config
        self.config = cfg
        self.obs_dim, self.action_dim = agent.obs_dim, agent.action_dim
        self.params = jax.tree_util.tree_map(jnp.asarray, params)
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.guided = guidance is not None
        self.guidance_summary = guidance.summary() if guidance is not None else None
        self.guidance_mode = mode = cfg.guidance_mode
        self.sampler_variance = sampler_variance = cfg.sampler_variance
        schedule = agent.schedule
        sigma2 = guidance_variances(schedule, cfg)
        if guidance is not None:
            gp = guidance.gp
            ls = np.broadcast_to(np.asarray(gp.hyper.lengthscale, np.float64), (self.obs_dim,))
            # fold standardisation and lengthscale into one input scaling: z = (s - mean) / (std * l)
            scale = 1.0 / (guidance.state_std * ls)
            xz = gp.x / ls  # gp.x is already standardised
            g = {"x": jnp.asarray(xz, jnp.float32), "x_sq": jnp.asarray(np.sum(xz**2, 1), jnp.float32),
                 "mean": jnp.asarray(guidance.state_mean, jnp.float32), "scale": jnp.asarray(scale, jnp.float32),
                 "alpha": jnp.asarray(gp.alpha, jnp.float32), "w_t": jnp.asarray(gp.chol_inv.T, jnp.float32)}
            self.gp_arrays = g
            sp2 = float(gp.hyper.signal_variance)
        else:
            self.gp_arrays = None
            sp2 = 1.0

        def gp_predict(g, obs):
            z = (obs - g["mean"]) * g["scale"]
            d2 = jnp.maximum(jnp.sum(z * z, 1)[:, None] + g["x_sq"][None] - 2.0 * z @ g["x"].T, 0.0)
            k = sp2 * jnp.exp(-0.5 * d2)  # (batch, n)
            mu = k @ g["alpha"]
            v = k @ g["w_t"]
            var = jnp.maximum(sp2 - jnp.sum(v * v, axis=1), 0.0)
            return mu, var

        def act(params, g, obs, key, t, index):
            key = row_keys(key, t, index)  # row i's noise from its own key (gpdp.rows); inside the jit
            eps_fn = agent.eps_fn(params["noise"])
            if g is None:
                return sample(eps_fn, schedule, obs, key, agent.action_dim, variance=sampler_variance)
            mu_w, var = gp_predict(g, obs)
            if cfg.clip_guided_mean:
                mu_w = jnp.clip(mu_w, -1.0, 1.0)

            def guide(mu, step):  # eq. 6, Sigma_theta = sigma2[step]
                return guidance_term(mu, mu_w, var, sigma2[step], sp2, mode)

            return sample(eps_fn, schedule, obs, key, agent.action_dim, guidance=guide, variance=sampler_variance,
                          guide_last_step=cfg.guide_last_step, clip_each_step=cfg.clip_guided_mean)

        self._act = jax.jit(act)
        self._gp_predict = jax.jit(gp_predict)
        self.seed(seed)

    def seed(self, seed: int) -> None:
        self._key = jax.random.PRNGKey(seed)
        self._t = 0

    def act(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise GPDPError(f"GPDP policy expects observations of shape (batch, {self.obs_dim}), "
                            f"got {tuple(obs.shape)}")
        t, g = np.uint32(self._t), self.gp_arrays if self.guided else None
        a = in_rows(lambda x, index: self._act(self.params, g, x, self._key, t, index), obs)
        self._t += 1
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)

    def gp_posterior(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GP mean (batch, action_dim) and variance (batch,) at these states, as the policy sees them."""
        if not self.guided:
            raise GPDPError("this policy has no guidance")
        obs = np.asarray(observations, np.float32)
        both = in_rows(lambda x, index: np.concatenate([np.asarray(v).reshape(len(x), -1)
                                                         for v in self._gp_predict(self.gp_arrays, x)], 1), obs)
        return both[:, :-1], both[:, -1]

    def sampler_settings(self) -> dict:
        """The sampling options in effect, for results records."""
        return {"guided": self.guided, **{f: getattr(self.config, f) for f in SAMPLER_FIELDS}}

    @classmethod
    def load(cls, path: str | Path, guidance: bool = True, seed: int = 0, **sampler_overrides) -> GPDPPolicy:
        """`sampler_overrides`: SAMPLER_FIELDS to use instead of the checkpoint's (None leaves one as saved)."""
        path = Path(path)
        params, meta = load_params(path, "agent", kind=KIND)
        config = GPDPConfig.from_dict(meta["config"])
        unknown = set(sampler_overrides) - set(SAMPLER_FIELDS)
        if unknown:
            raise GPDPError(f"not a sampling option: {sorted(unknown)}; choose from {', '.join(SAMPLER_FIELDS)}")
        config = replace(config, **{k: v for k, v in sampler_overrides.items() if v is not None})
        agent = GPDP(config, meta["obs_dim"], meta["action_dim"])
        _check_params(agent, params, path)
        g = Guidance.load(path / "guidance.npz") if guidance else None
        return cls(agent, params, g, meta["action_low"], meta["action_high"], seed)


def _check_params(agent: GPDP, params: dict, path: Path) -> None:
    """Fail with a message naming the difference if params do not fit the agent's networks."""
    template = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    expected = {"noise": template.noise, "q": template.q, "v": template.v}
    got_shapes = jax.tree_util.tree_map(lambda x: tuple(np.shape(x)), params)
    exp_shapes = jax.tree_util.tree_map(lambda x: tuple(x.shape), expected)
    if got_shapes != exp_shapes:
        flat_g = dict(jax.tree_util.tree_flatten_with_path(got_shapes, is_leaf=lambda x: isinstance(x, tuple))[0])
        flat_e = dict(jax.tree_util.tree_flatten_with_path(exp_shapes, is_leaf=lambda x: isinstance(x, tuple))[0])
        diffs = [f"{jax.tree_util.keystr(k)}: checkpoint {flat_g.get(k)} vs config {v}"
                 for k, v in flat_e.items() if flat_g.get(k) != v][:3]
        raise CheckpointError(f"checkpoint {path} does not match its configuration: {'; '.join(diffs)}")
