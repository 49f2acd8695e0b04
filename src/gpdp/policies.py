"""Policy specs for the CLI: `random`, `sac-s:PATH`, `sac-d:PATH`, `gpdp:PATH`, `diffusion:PATH`, `dql:PATH`.

For SAC, PATH may also be an environment id (`sac-d:Walker2d-v5`): that names the agent shipped with
the package for that environment. Any other PATH is a checkpoint folder.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from gpdp.errors import GPDPError

KINDS = ("random", "sac-s", "sac-d", "gpdp", "diffusion", "dql")


def shipped_agent_dir(env_id: str) -> Path | None:
    """Folder of the SAC agent shipped for `env_id`, or None if there is none."""
    root = resources.files("gpdp") / "assets" / env_id / "sac"
    path = Path(str(root))
    return path if (path / "policy.json").exists() else None


def resolve_sac_path(path: str) -> Path:
    p = Path(path)
    if p.exists():
        return p
    shipped = shipped_agent_dir(path)
    if shipped is not None:
        return shipped
    raise GPDPError(f"no SAC checkpoint at {path!r} and no shipped agent for an environment of that name")


def parse_spec(spec: str) -> tuple[str, str | None]:
    kind, _, path = spec.partition(":")
    if kind not in KINDS:
        raise GPDPError(f"unknown policy kind {kind!r} in {spec!r}; choose one of {', '.join(KINDS)} "
                        "(as KIND or KIND:PATH)")
    if kind == "random":
        if path:
            raise GPDPError("the random policy takes no path")
        return kind, None
    if not path:
        raise GPDPError(f"policy {kind!r} needs a checkpoint: {kind}:PATH")
    return kind, path


def load_policy(spec: str, env_id: str, seed: int = 0, guidance: bool = True, **options):
    """Build the evaluation policy a spec names, checked against the environment's dimensions."""
    from gpdp.envs import env_spec

    kind, path = parse_spec(spec)
    es = env_spec(env_id)
    if kind == "random":
        from gpdp.evaluate import RandomPolicy

        return RandomPolicy(es.action_low, es.action_high, seed)
    if kind in ("sac-s", "sac-d"):
        from gpdp.sac import SACPolicy

        policy = SACPolicy.load(resolve_sac_path(path), deterministic=(kind == "sac-d"), seed=seed)
    elif kind in ("gpdp", "diffusion"):
        from gpdp.agents.gpdp import GPDPPolicy

        policy = GPDPPolicy.load(path, guidance=guidance and kind == "gpdp", seed=seed, **options)
    else:  # dql
        from gpdp.agents.diffusion_ql import DQLPolicy

        policy = DQLPolicy.load(path, seed=seed, **options)
    if policy.obs_dim != es.obs_dim or policy.action_dim != es.action_dim:
        raise GPDPError(f"{spec} was trained for observations of dim {policy.obs_dim} and actions of dim "
                        f"{policy.action_dim}, but {env_id} has {es.obs_dim} and {es.action_dim}")
    return policy
