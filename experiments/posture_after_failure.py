"""Why does a shifted episode not run (or walk) again after the failure? For each policy, replay the protocol's
shifted episodes (the same reset seeds, policy seed and failure as `gpdp evaluate --condition shifted`, so the
returns equal the evaluation record's) and record the torso's pitch: a planar MuJoCo runner (HalfCheetah,
Hopper, Walker2d: observation 1 is the root's rotation about y) that has turned over lies with |pitch| > pi/2.
Per episode: the return, whether it earns at least half its pre-failure reward rate after the window (the
report's "walking again"), whether it is turned over for most of the steps after the window, and its mean
forward speed after the window.

    python experiments/posture_after_failure.py --env HalfCheetah-v5 \
        --policy gpdp:results/tasks/halfcheetah-v5/runs/gpdp-seed0 \
        --policy diffusion:results/tasks/halfcheetah-v5/runs/gpdp-seed0 \
        --out results/tasks/halfcheetah-v5/diagnostics/posture_after_failure.json
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from gpdp.checkpoint import atomic_write_json, provenance
from gpdp.envs import FORWARD_SPEED_INDEX, default_shift, forward_speed_index
from gpdp.errors import GPDPError
from gpdp.evaluation import episode_seed, run_episodes
from gpdp.policies import load_policy


def posture(spec: str, env_id: str, episodes: int) -> dict:
    speed = forward_speed_index(env_id)
    if speed is None:
        raise GPDPError(f"posture needs a planar runner ({', '.join(FORWARD_SPEED_INDEX)}), not {env_id}")
    kind = spec.partition(":")[0]
    options = {}
    if kind in ("gpdp", "diffusion", "dql"):  # the recommended sampler, as the sweep's table evaluates
        from gpdp.agents.diffusion_ql import DQLConfig
        from gpdp.agents.gpdp import GPDPConfig
        from gpdp.profiles import sampler_options

        options = sampler_options("recommended", DQLConfig if kind == "dql" else GPDPConfig)
    pol = load_policy(spec, env_id, seed=0, **options)
    if hasattr(pol, "seed"):
        pol.seed(0)  # as evaluate() does at the start of a condition
    shift = default_shift(env_id)
    a, b = shift.first_step, shift.first_step + shift.num_steps
    seeds = [episode_seed(n, 0) for n in range(episodes)]
    out = []
    for res in run_episodes(pol, env_id, seeds, shift=shift, progress=False, record_observations=True):
        r, obs = res.rewards, res.observations
        pitch = np.abs(obs[:, 1])
        after = slice(b, len(r))
        again = len(r) > b and r[after].sum() / (len(r) - b) >= 0.5 * r[:a].sum() / a
        out.append({"seed": res.seed, "return": res.total_return, "runs_again": bool(again),
                    "turned_over_after": bool(len(r) > b and np.mean(pitch[after] > np.pi / 2) > 0.5),
                    "max_pitch_during": float(pitch[a:b].max()), "pitch_at_end": float(obs[-1, 1]),
                    "speed_after": float(obs[after, speed].mean()) if len(r) > b else None})
    n_again = sum(e["runs_again"] for e in out)
    over = [e for e in out if e["turned_over_after"]]
    return {"policy": spec, "episodes": out, "runs_again": n_again, "turned_over": len(over),
            "turned_over_and_not_again": sum(not e["runs_again"] for e in over),
            "not_again_and_upright": sum(not e["runs_again"] and not e["turned_over_after"] for e in out)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--policy", action="append", required=True,
                    help="gpdp:RUN, diffusion:RUN (the same networks unguided), dql:RUN, sac-d:..., repeatable")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    try:
        rows = [posture(p, args.env, args.episodes) for p in args.policy]
    except GPDPError as exc:
        print(f"posture_after_failure: error: {exc}", file=sys.stderr)
        return 2
    print("policy | runs again | turned over | turned over and not again | not again, upright | returns")
    for r in rows:
        rets = ", ".join(f"{e['return']:.0f}{'*' if e['turned_over_after'] else ''}" for e in r["episodes"])
        print(f"{r['policy']} | {r['runs_again']}/{len(r['episodes'])} | {r['turned_over']} | "
              f"{r['turned_over_and_not_again']} | {r['not_again_and_upright']} | {rets}")
    print("(* turned over for most of the steps after the failure)")
    if args.out:
        atomic_write_json(args.out, {"env_id": args.env, "failure": default_shift(args.env).to_dict(),
                                     "policies": rows, **provenance()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
