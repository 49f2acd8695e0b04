"""The paper's claims judged under another profile, on the same trained networks (nothing is retrained).

For a finished reproduce folder (e.g. results/walker2d-v5-hours) and a profile, builds OUT/runs/ with a copy of
every finished GPDP agent whose guidance is refitted with the profile's GP settings, links the D-QL agents and
the dataset, and runs `gpdp reproduce --evaluate-only --profile PROFILE` there: Table 1 over the same training
seeds, with the profile's sampler and episode seeds for every policy. Training-time settings of a profile (the
authors' beta_min = 1) are not applied: those need their own training runs, and the report says so.

    python experiments/profile_claims.py results/walker2d-v5-hours --profile paper \
        --out results/walker2d-v5-hours/profiles/paper --seeds 0,1,2

A folder written by `gpdp sweep` (any task, e.g. results/tasks/hopper-v5) is judged at its own scale with
`--preset source`: the preset, the task and the behaviour agent come from the folder's plan.json.

    python experiments/profile_claims.py results/tasks/hopper-v5 --preset source --profile authors \
        --out results/tasks/hopper-v5/profiles/authors --seeds 0,1,2

`--gpdp-run gpdp-authors` takes the GPDP agents from runs/gpdp-authors-seed<S> instead (trained with the
profile's training settings, e.g. `--beta-min 1`), so the profile is judged on networks it trained:

    python experiments/profile_claims.py results/walker2d-v5-hours --profile authors --gpdp-run gpdp-authors \
        --out results/walker2d-v5-hours/profiles/authors-trained --seeds 0
"""

from __future__ import annotations

import argparse
import os
import shutil
from dataclasses import replace
from pathlib import Path

from gpdp.agents.gpdp import GUIDANCE_FIELDS, refit_guidance
from gpdp.checkpoint import read_json
from gpdp.data import OfflineDataset
from gpdp.profiles import profile_values
from gpdp.reproduce import PRESETS, Preset, reproduce


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("source", type=Path, help="a reproduce folder with runs/ and dataset.npz")
    p.add_argument("--profile", required=True, choices=("paper", "authors", "recommended"))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--preset", default="hours",
                   help="a reproduce preset, or `source`: the preset, task and behaviour agent of SOURCE/plan.json")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--gpdp-run", default="gpdp", help="GPDP run folders are runs/<this>-seed<S>")
    a = p.parse_args()
    seeds = tuple(int(s) for s in a.seeds.split(","))
    runs = a.out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    if not (a.out / "dataset.npz").exists():
        os.symlink((a.source / "dataset.npz").resolve(), a.out / "dataset.npz")
    ds = OfflineDataset.load(a.out / "dataset.npz")
    guidance = {k: v for k, v in profile_values(a.profile).items() if k in GUIDANCE_FIELDS}
    for seed in seeds:
        src = a.source / "runs" / f"{a.gpdp_run}-seed{seed}"
        dst = runs / f"gpdp-seed{seed}"
        if (src / "agent.json").exists() and not (dst / "guidance.npz").exists():
            dst.mkdir(exist_ok=True)
            for f in ("agent.json", "agent.msgpack", "config.json"):
                shutil.copy(src / f, dst / f)
            print(f"refitting {dst} with the {a.profile} profile's GP settings {guidance}", flush=True)
            refit_guidance(dst, ds, guidance, seed=seed, profile=a.profile)
        q = a.source / "runs" / f"dql-seed{seed}"
        if (q / "agent.json").exists() and not (runs / q.name).exists():
            os.symlink(q.resolve(), runs / q.name)
    env_id, behaviour = "Walker2d-v5", None
    if a.preset == "source":
        plan = read_json(a.source / "plan.json", "plan")
        preset = Preset(**{**plan["preset"], "seeds": seeds, "hidden": tuple(plan["preset"]["hidden"])})
        env_id, behaviour = plan["env_id"], plan.get("behaviour")
    else:
        preset = replace(PRESETS[a.preset], seeds=seeds)
    reproduce(preset, a.out, env_id=env_id, behaviour=behaviour, profile=a.profile, evaluate_only=True,
              progress=False, curves=False)


if __name__ == "__main__":
    main()
