"""Does a bfloat16-matmul GPDP learn what the float32 one learns? The update-speed issue's equivalence check.

Evaluates `RUNS/gpdp-<precision>-seed<k>` (trained by results/bench/precision/train.sh: 100k updates on the
hours dataset, the recommended profile, snapshots every 25k) with the protocol (10 episodes per condition,
the protocol's episode seeds, policy seed 0): the final agent with its guidance, and every snapshot (guidance
refitted on it with the run's own settings, as `gpdp reproduce` does for its curves). Each evaluation is cached
in OUT/evals/, so a stopped run continues. Writes OUT/equivalence.json, OUT/equivalence.md and
OUT/curves.png (normal and shifted return against updates, both precisions side by side).

    python experiments/precision_equivalence.py [--runs results/bench/precision/runs]
        [--dataset results/walker2d-v5-hours/dataset.npz] [--out results/bench/precision]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

PRECISIONS = ("float32", "bfloat16")


def evaluate_run(path: Path, cache: Path, dataset, env_id: str, episodes: int) -> dict:
    from gpdp.agents.gpdp import GPDPPolicy, refit_guidance
    from gpdp.checkpoint import atomic_write_json, read_json
    from gpdp.evaluation import evaluate

    if path.parent.name == "snapshots":
        f = cache / f"{path.parent.parent.name}-{path.name}.json"
    else:
        f = cache / f"{path.name}-final.json"
    if f.exists():
        return read_json(f, "evaluation record")
    if not (path / "guidance.npz").exists():
        refit_guidance(path, dataset, {})
    pol = GPDPPolicy.load(path, seed=0)
    meta = json.loads((path / "agent.json").read_text())
    rec = {"agent": str(path), "updates": meta["trained_steps"], "matmul_precision": meta["config"].get(
        "matmul_precision", "float32"), "seed": meta["seed"],
        "conditions": {c: {k: v for k, v in evaluate(pol, env_id, c, episodes, seed=0, progress=False).items()
                           if k != "episodes"} for c in ("normal", "shifted")}}
    atomic_write_json(f, rec)
    return rec


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=Path, default=Path("results/bench/precision/runs"))
    ap.add_argument("--dataset", default="results/walker2d-v5-hours/dataset.npz")
    ap.add_argument("--out", type=Path, default=Path("results/bench/precision"))
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--env", default="Walker2d-v5")
    args = ap.parse_args()
    from gpdp.checkpoint import atomic_write_json
    from gpdp.data import OfflineDataset

    dataset = OfflineDataset.load(args.dataset)
    cache = args.out / "evals"
    cache.mkdir(parents=True, exist_ok=True)
    finals: dict[str, list[dict]] = {p: [] for p in PRECISIONS}
    curves: dict[str, list[dict]] = {p: [] for p in PRECISIONS}
    for precision in PRECISIONS:
        for run in sorted(args.runs.glob(f"gpdp-{precision}-seed*")):
            if not (run / "agent.json").exists():
                print(f"skipping {run}: not finished")
                continue
            final_step = json.loads((run / "agent.json").read_text())["trained_steps"]
            for snap in sorted((run / "snapshots").glob("step-*")):
                if int(snap.name[5:]) == final_step:
                    continue  # the same parameters as the final agent, which stands for it
                print(f"evaluating {snap}", flush=True)
                curves[precision].append(evaluate_run(snap, cache, dataset, args.env, args.episodes))
            print(f"evaluating {run}", flush=True)
            rec = evaluate_run(run, cache, dataset, args.env, args.episodes)
            finals[precision].append(rec)
            curves[precision].append(rec)

    def mean(recs, cond):
        return statistics.mean(r["conditions"][cond]["average"] for r in recs)

    summary: dict = {}
    lines = ["# bfloat16 vs float32 matmuls: what GPDP learns", "",
             f"`python experiments/precision_equivalence.py` over `{args.runs}` (GPDP, recommended profile, 100k "
             "updates on the hours dataset, trained by `results/bench/precision/train.sh`); the final agents with "
             f"their guidance, {args.episodes} episodes per condition with the protocol's episode seeds.", "",
             "| matmuls | seed | normal | shifted |", "|---|---:|---:|---:|"]
    for precision in PRECISIONS:
        for r in sorted(finals[precision], key=lambda r: r["seed"]):
            lines.append(f"| {precision} | {r['seed']} | {r['conditions']['normal']['average']:.1f} | "
                         f"{r['conditions']['shifted']['average']:.1f} |")
    lines += ["", "| condition | float32 mean (seed range) | bfloat16 mean (seed range) | difference | "
              "within seed noise |", "|---|---:|---:|---:|---|"]
    if all(len(finals[p]) >= 2 for p in PRECISIONS):
        for cond in ("normal", "shifted"):
            vals = {p: [r["conditions"][cond]["average"] for r in finals[p]] for p in PRECISIONS}
            ranges = {p: max(v) - min(v) for p, v in vals.items()}
            diff = statistics.mean(vals["bfloat16"]) - statistics.mean(vals["float32"])
            noise = max(ranges.values())
            within = abs(diff) <= noise
            summary[cond] = {"float32": vals["float32"], "bfloat16": vals["bfloat16"], "difference": diff,
                             "seed_noise": noise, "within_seed_noise": within}
            lines.append(f"| {cond} | {statistics.mean(vals['float32']):.1f} ({min(vals['float32']):.0f}-"
                         f"{max(vals['float32']):.0f}) | {statistics.mean(vals['bfloat16']):.1f} "
                         f"({min(vals['bfloat16']):.0f}-{max(vals['bfloat16']):.0f}) | {diff:+.1f} | "
                         f"{'yes' if within else 'NO'} (largest seed range {noise:.0f}) |")
    ref_dir = Path("results/walker2d-v5-hours/evals/curves")
    refs = sorted(ref_dir.glob("gpdp-seed*-gpdp-step-0100000.json"))
    if refs:
        lines += ["", "The hours campaign's float32 GPDP runs (300k updates, commit 7ab2f3e) at the same 100k updates, "
                  f"from their learning-curve evaluations (`{ref_dir}`, guidance refitted on the snapshot):", "",
                  "| run | normal | shifted |", "|---|---:|---:|"]
        for f in refs:
            r = json.loads(f.read_text())
            lines.append(f"| {r['run']} at {r['updates']} | {r['conditions']['normal']['average']:.1f} | "
                         f"{r['conditions']['shifted']['average']:.1f} |")
        summary["hours_float32_at_100k"] = [json.loads(f.read_text())["conditions"] for f in refs]
    # Diffusion-QL: bfloat16 runs (train.sh bfloat16 SEEDS dql) against the campaign's float32 runs at 100k
    dql_rows = []
    for run in sorted(args.runs.glob("dql-bfloat16-seed*")):
        if not (run / "agent.json").exists():
            print(f"skipping {run}: not finished")
            continue
        seed = int(run.name.rpartition("seed")[2])
        f = cache / f"{run.name}-final.json"
        if f.exists():
            rec = json.loads(f.read_text())
        else:
            from gpdp.agents.diffusion_ql import DQLPolicy
            from gpdp.evaluation import evaluate

            print(f"evaluating {run}", flush=True)
            pol = DQLPolicy.load(run, seed=0)
            rec = {"agent": str(run), "seed": seed, "matmul_precision": "bfloat16",
                   "conditions": {c: {k: v for k, v in evaluate(pol, args.env, c, args.episodes, seed=0,
                                                                progress=False).items() if k != "episodes"}
                                  for c in ("normal", "shifted")}}
            atomic_write_json(f, rec)
        ref = ref_dir / f"dql-seed{seed}-d-ql-step-0100000.json"
        ref_rec = json.loads(ref.read_text()) if ref.exists() else None
        dql_rows.append((seed, rec, ref_rec))
    if dql_rows:
        lines += ["", "Diffusion-QL, 100k updates: bfloat16 (this folder) against the hours campaign's float32 run "
                  "of the same seed at 100k (its learning-curve evaluation; constant learning rate, so the first 100k "
                  "updates of the 150k run are a 100k run):", "",
                  "| seed | float32 normal / shifted | bfloat16 normal / shifted |", "|---:|---:|---:|"]
        for seed, rec, ref_rec in dql_rows:
            f32 = "not evaluated"
            if ref_rec:
                f32 = " / ".join(f"{ref_rec['conditions'][c]['average']:.1f}" for c in ("normal", "shifted"))
            lines.append(f"| {seed} | {f32} | {rec['conditions']['normal']['average']:.1f} / "
                         f"{rec['conditions']['shifted']['average']:.1f} |")
        summary["dql"] = [{"seed": s_, "bfloat16": r["conditions"], "float32": rr["conditions"] if rr else None}
                          for s_, r, rr in dql_rows]
    lines += ["", "Seed noise: the larger of the two precisions' ranges over their training seeds; a difference of "
              "the means inside it is not evidence that the precision changed what GPDP learns. Learning curves: "
              "curves.png (every 25k updates, guidance refitted on each snapshot)."]
    atomic_write_json(args.out / "equivalence.json", {"finals": finals, "curves": curves, "summary": summary})
    (args.out / "equivalence.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)
        colors = {"float32": "tab:blue", "bfloat16": "tab:orange"}
        for ax, cond in zip(axes, ("normal", "shifted"), strict=True):
            for precision in PRECISIONS:
                seeds = sorted({r["seed"] for r in curves[precision]})
                for k, seed in enumerate(seeds):
                    pts = sorted((r["updates"], r["conditions"][cond]["average"]) for r in curves[precision]
                                 if r["seed"] == seed)
                    ax.plot(*zip(*pts, strict=True), marker="o", color=colors[precision],
                            linestyle="-" if k == 0 else "--", label=f"{precision} seed {seed}")
            ax.set_title(f"GPDP, {cond}")
            ax.set_xlabel("updates")
            ax.set_ylabel("average return (10 episodes)")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.out / "curves.png", dpi=120)
    except ImportError:
        print("matplotlib missing: no curves.png (pip install -e '.[plots]')")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
