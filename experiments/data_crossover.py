"""Which half of a dataset teaches GPDP to get up after the actuator failure? Swap the halves of two datasets of
the medium-expert recipe and train GPDP on each mix.

The recipe campaign (results/walker2d-v5-recipes) found one behaviour agent, the authors' recipe at seed 0, on
whose data GPDP (and its networks without guidance) walks again after the failure, and eight on whose data it
never does; no measured trait of the datasets separates it from the others (results/walker2d-v5-recipes/traits.md).
A dataset of the recipe is two halves (docs/protocol.md): the expert half, episodes of the behaviour agent's
stochastic policy (SAC-S), and the medium half, episodes of its deterministic policy (SAC-D) that switch to
random actions at a random step. Mixing the halves of a dataset on which GPDP gets up (A) with those of one on
which it does not (B) tells which half carries it:

    A-expert + B-medium    and    B-expert + A-medium

Each mix is a 1e6-transition dataset (the expert episodes of one, then the medium episodes of the other, whole
episodes, so each half keeps its own size). GPDP trains on it as the campaign's GPDP runs do (recommended
profile, training seed 0, 100k updates), and GPDP, its networks without guidance and the two parents' GPDP runs
are evaluated with the protocol, 30 episodes per condition. Everything is resumable: a mix whose file exists is
checked against its recorded hash, a training run resumes from its checkpoint (`gpdp train ... --resume`), an
evaluation whose record exists is read, not rerun. The steps run in this process, as `gpdp sweep` runs its
own; SIGTERM / Ctrl-C stops a training run at its next checkpoint, or starts no further step; run the same
command again to go on.

    python experiments/data_crossover.py                       # A = authors-sac0, B = authors-sac1
    python experiments/data_crossover.py --a TASK_DIR --b TASK_DIR --out DIR

A task folder holds `dataset.npz` and `runs/gpdp-seed0` (a task of results/walker2d-v5-recipes/sweep.toml).
Writes, in --out: `<mix>/dataset.json` (the mix's hash and parents; the datasets themselves are not committed),
`<mix>/runs/gpdp-seed0`, `evaluations/*.json`, and table.md / results.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from _steps import Steps, Stopped, failed

from gpdp.checkpoint import atomic_write, atomic_write_json, git_commit
from gpdp.collect import EXPERT, MEDIUM
from gpdp.data import OfflineDataset
from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted
from gpdp.records import read_record

RECIPES = Path("results/walker2d-v5-recipes")
RUN = Path("runs") / "gpdp-seed0"
TRAIN = ["--seed", "0", "--steps", "100000", "--updates-per-dispatch", "500", "--checkpoint-every", "25000",
         "--log-every", "5000", "--profile", "recommended", "--quiet", "--resume"]
# the metadata a mix must share with both parents for one to stand in for the other
SAME = ("env_id", "obs_dim", "action_dim", "action_low", "action_high", "source_names")


def halves(ds: OfflineDataset) -> dict[int, np.ndarray]:
    """The episode indices of each source (EXPERT, MEDIUM)."""
    src = ds.episode_sources()
    if src is None:
        raise GPDPError("the dataset has no `sources` (expert / medium per transition): it was not made by the "
                        "medium-expert recipe (gpdp collect dataset)")
    return {s: np.flatnonzero(src == s) for s in (EXPERT, MEDIUM)}


def crossover(expert_from: OfflineDataset, medium_from: OfflineDataset) -> OfflineDataset:
    """The expert episodes of `expert_from`, then the medium episodes of `medium_from`, whole; the metadata of
    `expert_from` with both parents' hashes."""
    for key in SAME:
        if expert_from.metadata.get(key) != medium_from.metadata.get(key):
            raise GPDPError(f"the two datasets differ in {key} ({expert_from.metadata.get(key)!r} and "
                            f"{medium_from.metadata.get(key)!r}): their halves cannot be mixed")
    e, m = halves(expert_from)[EXPERT], halves(medium_from)[MEDIUM]
    if not len(e) or not len(m):
        raise GPDPError(f"a dataset has no {'expert' if not len(e) else 'medium'} episodes to mix")
    a, b = expert_from.select_episodes(e), medium_from.select_episodes(m)
    arrays = {k: np.concatenate([a.arrays()[k], b.arrays()[k]]) for k in a.arrays()}
    meta = {k: v for k, v in expert_from.metadata.items() if k not in ("content_hash", "schema_version")}
    meta.update(made_by="experiments/data_crossover.py (the expert half of one medium-expert dataset, the medium "
                        "half of another)",
                expert_half_from=expert_from.content_hash(), medium_half_from=medium_from.content_hash(),
                size=int(len(arrays["rewards"])))
    return OfflineDataset.from_arrays(arrays, meta)


def make_mix(path: Path, expert_path: Path, medium_path: Path) -> dict:
    """Write the mix at `path` (and `dataset.json` beside it) unless it exists with the recorded hash."""
    info_path = path.parent / "dataset.json"
    if path.exists():
        ds = OfflineDataset.load(path)
        info = json.loads(info_path.read_text()) if info_path.exists() else {}
        if info.get("hash") not in (None, ds.content_hash()):
            raise GPDPError(f"{path} is not the mix {info_path} records (hash {ds.content_hash()[:8]}..., recorded "
                            f"{info['hash'][:8]}...): move it away to make it again")
        if info:
            return info
    else:
        ds = crossover(OfflineDataset.load(expert_path), OfflineDataset.load(medium_path))
        path.parent.mkdir(parents=True, exist_ok=True)
        ds.save(path)
    src = ds.episode_sources()
    info = {"hash": ds.content_hash(), "transitions": len(ds), "expert_episodes": int((src == EXPERT).sum()),
            "medium_episodes": int((src == MEDIUM).sum()), "expert_half_from": str(expert_path),
            "medium_half_from": str(medium_path), "expert_half_hash": ds.metadata["expert_half_from"],
            "medium_half_hash": ds.metadata["medium_half_from"],
            "best_episode_return": float(ds.episode_returns().max())}
    atomic_write_json(info_path, info)
    return info


def trained(run: Path, dataset_hash: str, steps: int = 100_000) -> bool:
    """The run's final agent exists, for these updates on this dataset."""
    f = run / "agent.json"
    if not f.exists():
        return False
    d = json.loads(f.read_text())
    if d.get("dataset_hash") != dataset_hash:
        raise GPDPError(f"{run} was trained on the dataset {str(d.get('dataset_hash'))[:8]}..., not on the mix "
                        f"{dataset_hash[:8]}... beside it: move it away to train again")
    return int(d.get("trained_steps", 0)) >= steps


def evaluate(run_cmd, policy: str, out: Path, episodes: int) -> dict:
    if not out.exists():
        run_cmd(["evaluate", "--policy", policy, "--condition", "both", "--episodes", str(episodes),
                 "--out", str(out), "--quiet"])
    return read_record(out)


def summary(rec: dict) -> dict:
    from gpdp.report import bootstrap_ci, recovery_split

    shifted = [e["return"] for e in rec["conditions"]["shifted"]["episodes"]]
    lo, hi = bootstrap_ci(np.asarray(shifted))
    return {"normal": rec["conditions"]["normal"]["average"], "shifted": rec["conditions"]["shifted"]["average"],
            "shifted_ci95": [lo, hi], "shifted_first10": float(np.mean(shifted[:10])),
            "walks_again": recovery_split([rec])["recovered"], "episodes": len(shifted),
            "machine": rec.get("machine", {}), "git_commit": rec.get("git_commit")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--a", type=Path, default=RECIPES / "authors-sac0",
                   help="task folder of the dataset on which GPDP gets up (default: %(default)s)")
    p.add_argument("--b", type=Path, default=RECIPES / "authors-sac1",
                   help="task folder of the dataset on which it does not (default: %(default)s)")
    p.add_argument("--out", type=Path, default=Path("results/walker2d-v5-crossover"))
    p.add_argument("--episodes", type=int, default=30)
    args = p.parse_args(argv)
    if args.episodes < 1:
        print("data_crossover: error: --episodes must be positive", file=sys.stderr)
        return 2
    a, b = args.a.name, args.b.name
    rows: list[dict] = []
    try:
        for d in (args.a, args.b):
            for need in (d / "dataset.npz", d / RUN / "agent.json"):
                if not need.exists():
                    raise GPDPError(f"{need} not found: {d} must be a task folder with its dataset and its GPDP "
                                    "run (gpdp sweep results/walker2d-v5-recipes/sweep.toml --step ...)")
        mixes = {f"{a}-expert+{b}-medium": (args.a, args.b), f"{b}-expert+{a}-medium": (args.b, args.a)}
        with GracefulStop("the crossover") as stop:
            run_cmd = Steps(stop)
            for name, (e, m) in mixes.items():
                info = make_mix(args.out / name / "dataset.npz", e / "dataset.npz", m / "dataset.npz")
                run = args.out / name / RUN
                if not trained(run, info["hash"]):
                    run_cmd(["train", "gpdp", "--dataset", str(args.out / name / "dataset.npz"), "--out", str(run),
                             *TRAIN])
                rows.append({"dataset": name, "expert_half": e.name, "medium_half": m.name, "run": str(run),
                             "mix": info})
            for d in (args.a, args.b):
                rows.append({"dataset": d.name, "expert_half": d.name, "medium_half": d.name, "run": str(d / RUN)})
            ev = args.out / "evaluations"
            ev.mkdir(parents=True, exist_ok=True)
            for r in rows:
                for kind in ("gpdp", "diffusion"):
                    rec = evaluate(run_cmd, f"{kind}:{r['run']}", ev / f"{r['dataset']}-{kind}.json", args.episodes)
                    r[kind] = summary(rec)
    except (Interrupted, Stopped, GPDPError) as exc:
        return failed("data_crossover", exc)
    text = markdown(rows, args)
    record = {"kind": "gpdp-data-crossover", "git_commit": git_commit(), "a": str(args.a), "b": str(args.b),
              "episodes": args.episodes, "train": TRAIN, "rows": rows}
    atomic_write(args.out / "table.md", lambda fh: fh.write(text), mode="w")
    atomic_write_json(args.out / "results.json", record)
    print(text)
    return 0


def markdown(rows: list[dict], args) -> str:
    machine = rows[0]["gpdp"]["machine"]
    lines = ["# Which half of the data teaches GPDP to get up: the halves of two datasets swapped", "",
             f"Written by `python experiments/data_crossover.py --a {args.a} --b {args.b} --out {args.out}` at commit "
             f"{git_commit()}; GPDP recommended profile, training seed 0, 100k updates; {args.episodes} protocol "
             f"episodes per condition on {machine.get('cpu_model', '?')} ({machine.get('instruction_set', '?')}). "
             "'Walks again': at least half the pre-failure reward rate after the failure. The shifted interval is a "
             "95 % bootstrap over episodes.", "",
             "| dataset | expert half from | medium half from | GPDP normal | GPDP shifted [95 % CI] | first 10 | GPDP "
             "walks again | unguided shifted | unguided walks again |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        g, u = r["gpdp"], r["diffusion"]
        lines.append(f"| {r['dataset']} | {r['expert_half']} | {r['medium_half']} | {g['normal']:.1f} | "
                     f"{g['shifted']:.1f} [{g['shifted_ci95'][0]:.0f}, {g['shifted_ci95'][1]:.0f}] | "
                     f"{g['shifted_first10']:.1f} | {g['walks_again']}/{g['episodes']} | {u['shifted']:.1f} | "
                     f"{u['walks_again']}/{u['episodes']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
