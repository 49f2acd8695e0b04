"""Policy specs for the CLI: `random`, `sac-s:PATH`, `sac-d:PATH`, `gpdp:PATH`, `diffusion:PATH`, `dql:PATH`.

PATH is a checkpoint folder, or an environment id that names an agent shipped with the package for that
environment (`sac-d:Walker2d-v5`, `gpdp:Walker2d-v5`, ...): the SAC behaviour agent (`sac-s`, `sac-d`), the
trained GPDP agent with its guidance (`gpdp`; `diffusion` is the same networks without guidance) and the
trained Diffusion-QL agent (`dql`). A folder that exists wins over a shipped agent of the same name.
Each shipped folder holds a `shipped.json` naming the run, command, commit and dataset it came from.

`ENV@RECIPE` names an agent shipped for ENV that was made by another recipe than ours, kept beside ours in
`assets/ENV/<folder>-RECIPE/`: `sac-d:Walker2d-v5@authors` is the SAC agent trained as the paper's authors
trained theirs (`gpdp collect sac --profile authors`: fixed alpha 0.2, every episode from one start state).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from gpdp.errors import GPDPError

KINDS = ("random", "sac-s", "sac-d", "gpdp", "diffusion", "dql")


# policy kind -> (folder under assets/<env_id>/, the checkpoint header that marks a complete agent)
SHIPPED = {"sac-s": ("sac", "policy.json"), "sac-d": ("sac", "policy.json"), "gpdp": ("gpdp", "agent.json"),
           "diffusion": ("gpdp", "agent.json"), "dql": ("dql", "agent.json")}


def shipped_agent_dir(env_id: str, kind: str = "sac-d") -> Path | None:
    """Folder of the agent of `kind` shipped for `env_id`, or None if there is none."""
    folder, header = SHIPPED[kind]
    if not env_id or "/" in env_id or "\\" in env_id:
        return None
    env_id, _, recipe = env_id.partition("@")
    if recipe:
        if not recipe.isidentifier():
            return None
        folder = f"{folder}-{recipe}"
    path = Path(str(resources.files("gpdp") / "assets" / env_id / folder))
    return path if (path / header).exists() else None


def shipped_env_ids(kind: str) -> list[str]:
    """Environments with a shipped agent of `kind`."""
    root = Path(str(resources.files("gpdp") / "assets"))
    folder = SHIPPED[kind][0]
    names = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if shipped_agent_dir(d.name, kind) is not None:
            names.append(d.name)
        names += [f"{d.name}@{v.name[len(folder) + 1:]}" for v in sorted(d.glob(f"{folder}-*"))
                  if shipped_agent_dir(f"{d.name}@{v.name[len(folder) + 1:]}", kind) is not None]
    return names


def resolve_agent_path(kind: str, path: str) -> Path:
    """The checkpoint folder PATH names for a policy of `kind`: an existing folder, or a shipped agent."""
    p = Path(path)
    if p.exists():
        return p
    shipped = shipped_agent_dir(path, kind)
    if shipped is not None:
        return shipped
    names = ", ".join(f"{kind}:{e}" for e in shipped_env_ids(kind)) or "none"
    label = {"sac-s": "SAC", "sac-d": "SAC", "gpdp": "GPDP", "diffusion": "GPDP", "dql": "D-QL"}[kind]
    raise GPDPError(f"no {label} checkpoint folder at {path!r} and no shipped {kind} agent for an environment of "
                    f"that name (shipped: {names})")


def resolve_sac_path(path: str) -> Path:
    return resolve_agent_path("sac-d", path)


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


def trained_env_id(spec: str) -> str | None:
    """The environment the policy a spec names was trained for (from its checkpoint header); None for random."""
    import json

    kind, path = parse_spec(spec)
    if kind == "random":
        return None
    folder = resolve_agent_path(kind, path)
    header = folder / SHIPPED[kind][1]
    try:
        env_id = json.loads(header.read_text()).get("env_id")
    except (OSError, ValueError):
        raise GPDPError(f"cannot read {header}: is {folder} a complete {kind} checkpoint?") from None
    if not env_id:
        raise GPDPError(f"{header} does not say which environment it was trained for: pass --env")
    return env_id


def load_policy(spec: str, env_id: str, seed: int = 0, guidance: bool = True, **options):
    """Build the evaluation policy a spec names, checked against the environment's dimensions."""
    from gpdp.envs import env_spec

    kind, path = parse_spec(spec)
    es = env_spec(env_id)
    if kind == "random":
        from gpdp.evaluation import RandomPolicy

        return RandomPolicy(es.action_low, es.action_high, seed)
    if kind in ("sac-s", "sac-d"):
        from gpdp.agents.sac import SACPolicy

        policy = SACPolicy.load(resolve_sac_path(path), deterministic=(kind == "sac-d"), seed=seed)
    elif kind in ("gpdp", "diffusion"):
        from gpdp.agents.gpdp import GPDPPolicy

        policy = GPDPPolicy.load(resolve_agent_path(kind, path), guidance=guidance and kind == "gpdp", seed=seed,
                                 **options)
    else:  # dql
        from gpdp.agents.diffusion_ql import DQLPolicy

        policy = DQLPolicy.load(resolve_agent_path(kind, path), seed=seed, **options)
    if policy.obs_dim != es.obs_dim or policy.action_dim != es.action_dim:
        raise GPDPError(f"{spec} was trained for observations of dim {policy.obs_dim} and actions of dim "
                        f"{policy.action_dim}, but {env_id} has {es.obs_dim} and {es.action_dim}")
    try:
        trained = trained_env_id(spec)
    except GPDPError:  # a header that names no environment (a dataset without env_id): nothing to compare
        trained = None
    if trained and trained != env_id:  # the same dimensions (Walker2d-v5 and HalfCheetah-v5: 17 and 6) run silently
        import sys

        print(f"gpdp: warning: {spec} was trained on {trained}; evaluating it on {env_id}", file=sys.stderr)
    return policy
