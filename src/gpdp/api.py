"""The public Python API: what `import gpdp` offers, the same steps as the `gpdp` command.

    import gpdp

    data = gpdp.collect_dataset("Walker2d-v5", size=100_000, seed=0)   # or gpdp.load_dataset("d.npz" | "minari:ID")
    gpdp.train_gpdp(data, "runs/my-gpdp", steps=50_000, seed=0)
    policy = gpdp.load_policy("gpdp:runs/my-gpdp")
    result = gpdp.evaluate(policy, condition="both", episodes=10, seed=0)
    print(result["normal"]["average"], result["shifted"]["average"])

Every function raises `gpdp.GPDPError` (with a message that says what to do) on bad input, before writing
anything. Settings follow the command line's rules: a named `profile` (src/gpdp/profiles.py) first, then any
single setting given as a keyword argument, which wins.
"""

from __future__ import annotations

import dataclasses
import numbers
from pathlib import Path
from typing import Any

from gpdp.data import OfflineDataset
from gpdp.errors import GPDPError

__all__ = ["collect_dataset", "evaluate", "load_dataset", "load_policy", "train_dql", "train_gpdp", "train_sac"]


def load_dataset(source: str | Path) -> OfflineDataset:
    """An offline dataset from a `.npz` file written by gpdp, or a local Minari dataset as `"minari:ID"`.

    Returns an `OfflineDataset` (fields `observations (n, obs_dim)`, `actions (n, action_dim)`, `rewards (n,)`,
    `next_observations`, `terminations`, `truncations`; `.episodes()`, `.best_episodes(k)`, `.summary()`).
    """
    text = str(source)
    if text.startswith("minari:"):
        return OfflineDataset.from_minari(text[len("minari:"):])
    return OfflineDataset.load(text)


def collect_dataset(behaviour: str | Path = "Walker2d-v5", size: int = 1_000_000, seed: int = 0,
                    reset_seeds: str = "protocol", num_envs: int = 16, progress: bool | None = None) -> OfflineDataset:
    """Roll out the medium-expert dataset (half SAC-S episodes, half SAC-D switching to random actions).

    behaviour: a SAC checkpoint folder or an environment id with a shipped SAC agent ("Walker2d-v5").
    reset_seeds: "protocol" (every episode from its own start state) or "authors" (all from seed + 2203).
    Save it with `.save("d.npz")` or `.to_minari("my/dataset-v0")`.
    """
    from gpdp.collect import collect_dataset as _collect
    from gpdp.collect import load_behaviour_policy

    return _collect(load_behaviour_policy(str(behaviour)), _positive(size, "size"), _seed(seed),
                    num_envs=_positive(num_envs, "num_envs"), progress=progress, reset_seeds=reset_seeds)


def _dataset(dataset: OfflineDataset | str | Path) -> tuple[OfflineDataset, str | None]:
    if isinstance(dataset, OfflineDataset):
        ds, path = dataset, None
    else:
        ds, path = load_dataset(dataset), str(dataset)
    env_id = ds.metadata.get("env_id")
    if env_id:
        from gpdp.envs import env_spec

        es = env_spec(env_id)
        ds.check_env(es.obs_dim, es.action_dim, env_id)
    return ds, path


def _positive(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise GPDPError(f"{name} must be a positive integer, got {value!r}")
    return value


def _out(out: Any) -> Path:
    if isinstance(out, (str, Path)) and str(out):
        return Path(out)
    raise GPDPError(f"out must be the path of the run's folder, got {out!r}")


def _steps(steps: Any) -> int:
    return _positive(steps, "steps")


def _seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise GPDPError(f"seed must be an integer, got {seed!r}")
    return int(seed)


def _loop(algorithm: str, updates_per_dispatch, checkpoint_every, log_every) -> dict[str, int]:
    from gpdp.config import loop_settings

    given = {"updates_per_dispatch": updates_per_dispatch, "checkpoint_every": checkpoint_every,
             "log_every": log_every}
    return loop_settings(algorithm, **{k: None if v is None else _positive(v, k) for k, v in given.items()})


def _config(cls, profile: str | None, settings: dict[str, Any]):
    from gpdp.profiles import DEFAULT_PROFILE, config_for

    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(settings) - names)
    if unknown:
        raise GPDPError(f"unknown {cls.__name__} setting(s) {', '.join(unknown)}; see help({cls.__name__})")
    return config_for(cls, profile or DEFAULT_PROFILE, settings)


def train_gpdp(dataset: OfflineDataset | str | Path, out: str | Path, steps: int = 2_000_000, seed: int = 0,
               profile: str | None = None, resume: bool = False, force: bool = False, progress: bool | None = None,
               snapshot_every: int | None = None, updates_per_dispatch: int | None = None,
               checkpoint_every: int | None = None, log_every: int | None = None, **settings: Any) -> dict:
    """Train GPDP (diffusion policy + IQL critic, then the GP guidance) into the folder `out`.

    dataset: an `OfflineDataset` or a path (`.npz`, `minari:ID`). profile: "recommended" (default), "paper" or
    "authors". settings: any `GPDPConfig` field, e.g. `hidden=(256, 256, 256)`, `gp_points=1000`.
    `resume=True` continues an interrupted run from its last checkpoint, bit-identically. The loop settings
    (`updates_per_dispatch`, `checkpoint_every`, `log_every`, `snapshot_every`) default to `gpdp train`'s
    (gpdp.config.LOOP_DEFAULTS), so a run started here resumes from the command line and back. SIGINT or
    SIGTERM stops it at the next dispatch, after a checkpoint, and raises `gpdp.Interrupted`. Returns a summary
    (`step`, `done`, `guidance`, ...); the agent is then `load_policy(f"gpdp:{out}")`.
    """
    from gpdp.agents.gpdp import GPDPConfig
    from gpdp.agents.gpdp import train_gpdp as _train

    out = _out(out)
    ds, path = _dataset(dataset)
    loop = _loop("gpdp", updates_per_dispatch, checkpoint_every, log_every)
    return _train(_config(GPDPConfig, profile, settings), ds, out, steps=_steps(steps), seed=_seed(seed), resume=resume,
                  force=force, progress=progress, dataset_path=path, snapshot_every=snapshot_every, profile=profile,
                  **loop)


def train_dql(dataset: OfflineDataset | str | Path, out: str | Path, steps: int = 2_000_000, seed: int = 0,
              profile: str | None = None, resume: bool = False, force: bool = False, progress: bool | None = None,
              snapshot_every: int | None = None, updates_per_dispatch: int | None = None,
              checkpoint_every: int | None = None, log_every: int | None = None, **settings: Any) -> dict:
    """Train the Diffusion-QL baseline (Wang et al. 2023) into `out`; arguments as `train_gpdp`, settings are
    `DQLConfig` fields. The agent is then `load_policy(f"dql:{out}")`."""
    from gpdp.agents.diffusion_ql import DQLConfig
    from gpdp.agents.diffusion_ql import train_dql as _train

    out = _out(out)
    ds, path = _dataset(dataset)
    loop = _loop("dql", updates_per_dispatch, checkpoint_every, log_every)
    return _train(_config(DQLConfig, profile, settings), ds, out, steps=_steps(steps), seed=_seed(seed), resume=resume,
                  force=force, progress=progress, dataset_path=path, snapshot_every=snapshot_every, profile=profile,
                  **loop)


def train_sac(out: str | Path, env_id: str = "Walker2d-v5", steps: int = 1_000_000, seed: int = 0,
              profile: str | None = None, resume: bool = False, force: bool = False, progress: bool | None = None,
              **settings: Any) -> dict:
    """Train the SAC behaviour agent online in any continuous-control Gymnasium task, into `out`.

    profile "authors" trains as the paper's authors did (fixed alpha 0.2, every episode from seed + 2203);
    settings: `SACConfig` fields (`alpha=None` tunes the entropy weight automatically). The agent is then
    `load_policy(f"sac-d:{out}")` (its mean action) or `"sac-s:..."` (stochastic), and a `behaviour` for
    `collect_dataset`.
    """
    from gpdp.agents.sac import behaviour_config
    from gpdp.agents.sac import train_sac as _train

    cfg = behaviour_config(profile, **{**settings, "env_id": env_id, "total_steps": _steps(steps), "seed": _seed(seed)})
    return _train(cfg, _out(out), resume=resume, force=force, progress=progress, profile=profile)


def load_policy(spec: str, env_id: str | None = None, seed: int = 0, guidance: bool = True, **options: Any):
    """The policy a spec names, as `gpdp evaluate --policy` reads it.

    spec: `KIND:PATH` with KIND one of sac-s, sac-d, gpdp, diffusion (GPDP without guidance), dql, and PATH a
    checkpoint folder or, for the agents shipped with the package, an environment id ("gpdp:Walker2d-v5");
    or "random". env_id: the task it acts in (default: the one it was trained for). options: sampling
    overrides of diffusion policies (e.g. `sampler_variance="beta"`). The policy's `act(obs (batch, obs_dim))`
    returns actions (batch, action_dim) in the environment's bounds; it also carries `.env_id`.
    """
    from gpdp.policies import load_policy as _load
    from gpdp.policies import trained_env_id

    if not isinstance(spec, str):
        raise GPDPError(f"a policy spec is a string, KIND:PATH or random (e.g. 'gpdp:Walker2d-v5'), got {spec!r}")
    if env_id is None:
        env_id = trained_env_id(spec)
        if env_id is None:
            raise GPDPError("the random policy needs env_id")
    policy = _load(spec, env_id, seed=_seed(seed), guidance=guidance, **options)
    policy.env_id = env_id
    return policy


def evaluate(policy, env_id: str | None = None, condition: str = "normal", episodes: int = 10, seed: int = 0,
             episode_seeds: str = "protocol", progress: bool | None = False) -> dict:
    """Run the evaluation protocol: `episodes` episodes of `condition` ("normal", "shifted" or "both").

    policy: what `load_policy` returns (or any object with `act(obs (batch, obs_dim)) -> actions` and, unless
    `env_id` is given, `.env_id`), or a spec it reads ("gpdp:Walker2d-v5"), loaded with `seed`.

    Episode n resets with `seed + 2203 + n * 7**n` (episode_seeds="protocol") or `seed + 2203` for every
    episode ("authors", one start state). "shifted" zeroes the task's failing joints (gpdp.envs) for steps
    301..399 and runs every episode to the time limit. Returns one condition's record (`average`, `maximum`,
    `std`, `episodes` with each return and per-step rewards), or for "both" {"normal": ..., "shifted": ...}.
    """
    from gpdp.evaluation import CONDITIONS
    from gpdp.evaluation import evaluate as _evaluate

    seed = _seed(seed)
    episodes = _positive(episodes, "episodes")
    if isinstance(policy, str):
        policy = load_policy(policy, env_id, seed=seed)
    if not callable(getattr(policy, "act", None)):
        raise GPDPError(f"evaluate needs a policy with an act(obs) method (gpdp.load_policy gives one), got "
                        f"{type(policy).__name__}")
    env_id = env_id or getattr(policy, "env_id", None)
    if not env_id:
        raise GPDPError("evaluate needs env_id for a policy that does not carry one")
    if condition == "both":
        return {c: _evaluate(policy, env_id, c, episodes, seed, progress=progress, episode_seeds=episode_seeds)
                for c in CONDITIONS}
    return _evaluate(policy, env_id, condition, episodes, seed, progress=progress, episode_seeds=episode_seeds)
