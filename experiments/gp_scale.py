"""Guidance past the paper's limit: a GP over many good episodes, exact or sparse, on trained GPDP networks.

For each training seed's trained networks (nothing is retrained), the guidance is refitted with each variant
below (the recommended profile otherwise: sigma_p^2 = 4, standardised states, eq. 11 targets with beta_i
candidates, the run's own candidate key), and evaluated with the protocol (10 episodes, run seed 0) under the
normal condition, the protocol's failure, and two failures of our own design:

  right-leg   the other leg (Walker2d actions 0-2) off for the protocol's window (steps 301-399): the GP's
              states never saw it either, but it breaks the walker's symmetry the other way;
  long-left   the protocol's left leg off three times as long (steps 301-597): is there anything left to
              recover toward once the walker has been down for 300 steps?

The unguided diffusion policy of each seed is evaluated under the same four conditions for reference.
Records go to OUT/<variant>-seed<S>.json (kept: an interrupted run resumes); the refitted agents to
OUT/guidance/ (not committed: the script rebuilds them); OUT/gp_scale.md is the table.

    python experiments/gp_scale.py --runs results/walker2d-v5-hours/runs --seeds 0,1,2 \
        --dataset results/walker2d-v5-hours/dataset.npz --out results/gp-scale
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from gpdp.agents.gpdp import GPDPPolicy, refit_guidance
from gpdp.checkpoint import atomic_write_bytes, provenance
from gpdp.data import OfflineDataset
from gpdp.envs import ActuatorFailureConfig
from gpdp.evaluation import evaluate
from gpdp.records import read_record, write_record

# variant -> guidance options (None: the run's committed guidance file, the recommended exact GP on one episode)
VARIANTS = {
    "exact-1": None,
    "exact-1-ard": {"gp_ard": True},
    "sparse-1-m500": {"gp_inducing": 500},
    "sparse-10-m1000": {"gp_episodes": 10, "gp_inducing": 1000},
    "sparse-50-m1000": {"gp_episodes": 50, "gp_inducing": 1000},
}
CONDITIONS = {
    "normal": None,
    "shifted": ActuatorFailureConfig(),
    "right-leg": ActuatorFailureConfig(joints=(0, 1, 2)),
    "long-left": ActuatorFailureConfig(num_steps=297),
}


def evaluate_all(policy, episodes: int) -> dict:
    out = {}
    for name, shift in CONDITIONS.items():
        rec = evaluate(policy, "Walker2d-v5", "normal" if shift is None else "shifted", episodes, seed=0,
                       shift=shift, progress=False)
        out[name] = {k: v for k, v in rec.items() if k != "episodes"} | {
            "returns": [round(e["return"], 2) for e in rec["episodes"]]}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=Path, required=True, help="folder of gpdp-seed<S> runs")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--only", default=None, help="comma-separated variants (default: all)")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    names = args.only.split(",") if args.only else list(VARIANTS)
    args.out.mkdir(parents=True, exist_ok=True)
    ds = None
    for seed in seeds:
        run = args.runs / f"gpdp-seed{seed}"
        for name in ["unguided", *names]:
            f = args.out / f"{name}-seed{seed}.json"
            if f.exists():
                continue
            opts = VARIANTS.get(name)
            fit = None
            if name == "unguided":
                pol = GPDPPolicy.load(run, guidance=False, seed=0)
                where = run
            elif opts is None:
                pol = GPDPPolicy.load(run, seed=0)
                where = run
            else:
                where = args.out / "guidance" / f"{name}-seed{seed}"
                if not (where / "guidance.npz").exists():
                    ds = ds or OfflineDataset.load(args.dataset)
                    shutil.rmtree(where, ignore_errors=True)
                    where.mkdir(parents=True)
                    for part in ("agent.json", "agent.msgpack"):
                        shutil.copy2(run / part, where / part)
                    t0 = time.perf_counter()
                    fit = refit_guidance(where, ds, opts)["guidance"] | {"refit_seconds": time.perf_counter() - t0}
                    print(f"{name} seed {seed}: fitted in {fit['refit_seconds']:.1f} s", flush=True)
                pol = GPDPPolicy.load(where, seed=0)
            rec = {"variant": name, "training_seed": seed, "options": opts, "agent": str(where),
                   "guidance": pol.guidance_summary, "fit": fit, "conditions": evaluate_all(pol, args.episodes),
                   "provenance": provenance()}
            write_record(f, rec)  # the per-step rewards in a traces file beside it (gpdp.records)
            c = rec["conditions"]
            print(f"{name} seed {seed}: " + ", ".join(f"{k} {v['average']:.1f}" for k, v in c.items()), flush=True)
    write_table(args.out, seeds, ["unguided", *names])
    return 0


def write_table(out: Path, seeds: list[int], names: list[str]) -> None:
    cols = list(CONDITIONS)
    lines = ["| variant | states (episodes) | inducing | fit s | " + " | ".join(cols) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(cols)]
    per_seed = ["", "Per training seed (average of 10 episodes):", "",
                "| variant | seed | " + " | ".join(cols) + " |", "|---|---:|" + "---:|" * len(cols)]
    for name in names:
        recs = [read_record(out / f"{name}-seed{s}.json") for s in seeds
                if (out / f"{name}-seed{s}.json").exists()]
        if not recs:
            continue
        g = recs[0]["guidance"] or {}
        fits = [r["fit"]["fit_seconds"] for r in recs if r.get("fit")] or [
            (r["guidance"] or {}).get("fit_seconds") for r in recs if r.get("guidance")]
        fit_s = f"{np.mean([f for f in fits if f is not None]):.1f}" if any(f is not None for f in fits) else "-"
        cells = []
        for c in cols:
            avgs = [r["conditions"][c]["average"] for r in recs]
            cells.append(f"{np.mean(avgs):.1f} ± {np.std(avgs):.1f}")
        states = f"{g.get('points', '-')} ({g.get('episodes', 1)})" if g else "-"
        lines.append(f"| {name} | {states} | {g.get('inducing', 0) if g else '-'} | {fit_s} | "
                     + " | ".join(cells) + " |")
        for r in recs:
            per_seed.append(f"| {name} | {r['training_seed']} | "
                            + " | ".join(f"{r['conditions'][c]['average']:.1f}" for c in cols) + " |")
    head = [f"# GP guidance at scale (training seeds {', '.join(map(str, seeds))}; mean ± std over seeds of the "
            "10-episode averages)", "",
            "Conditions: normal; shifted = the protocol's left-leg failure (steps 301-399); right-leg = actions 0-2 "
            "off over the same window; long-left = the left leg off for steps 301-597. 'fit s' = the guidance fit "
            "(eq. 11 targets + GP) in seconds, on whatever else the machine ran.", ""]
    atomic_write_bytes(out / "gp_scale.md", "\n".join(head + lines + per_seed).encode() + b"\n")


if __name__ == "__main__":
    raise SystemExit(main())
