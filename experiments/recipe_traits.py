"""What in a dataset teaches GPDP to recover from the actuator failure? For each behaviour agent of the recipe
campaign (results/walker2d-v5-recipes/sweep.toml), traits of its 1e6-transition dataset against GPDP's shifted
average and its count of episodes that walk again after the failure (from the results.json that
experiments/recipes_table.py writes), with Spearman rank correlations over the datasets and a figure.

Traits (expert half = SAC-S episodes, medium half = SAC-D then random actions, docs/protocol.md):

- expert_falls: share of expert episodes that terminate (the agent fell);
- saturated: share of expert action components at the bounds (|a| > 0.99 in the normalised action space);
- action_spread: how much the expert's action varies at one state: the standard deviation of the actions of a
  state's k nearest expert states (standardised observations), averaged over action components and over
  random expert states;
- low_torso: share of all states with the torso below LOW_TORSO, between the gait's own lows and the fall
  (the shipped agent walks with the torso near 1.22 and no lower than 0.96 in its expert episodes, those low
  points in the first 110 steps; Walker2d-v5 terminates below 0.8);
- tilted: share of all states with the torso's pitch beyond TILTED rad either way (the shipped agent leans
  about 0.45 rad forward and no more than 0.87; terminal beyond 1.0);
- expert_low_torso, expert_tilted: the same over the expert half only (a stumble of the expert is where the
  data can show getting up);
- expert_dips_recovered: expert episodes per 100 in which the torso goes below LOW_TORSO or beyond TILTED and
  the episode then runs at least RECOVERY_STEPS more steps without terminating;
- expert_return_sd: the standard deviation of the expert episodes' returns;
- expert_return: their mean (how well the behaviour agent walks; the guidance is fitted on the best episode).

The height and pitch are observations 0 and 1 (Walker2d-v5 and Hopper-v5); the thresholds are Walker2d-v5's
and can be changed with options.

    python experiments/recipe_traits.py                                   # the campaign's datasets
    python experiments/recipe_traits.py --dataset NAME=PATH ...           # any datasets, traits only

Writes traits.md, traits.json and fig_traits.png beside the sweep file (or in --out). Reads the datasets and
the table only; trains and evaluates nothing. In campaign mode each dataset's traits are also written beside it
(TRAITS_FILE, a few hundred bytes, committed): the datasets (about 100 MB each) stay local, and a campaign that
runs over several machines uses the saved traits of a dataset that is no longer there, with the same settings
and, where the table has the row, the hash of the dataset GPDP trained on.

A task whose table waits for another run (its D-QL) can still give GPDP's numbers: its `control/gpdp-shifted.json`,
the record of `gpdp evaluate --policy gpdp:TASK/runs/gpdp-seed0 --condition shifted --episodes 30 --out ...`
(the table's own GPDP evaluation: the same run, protocol and episode seeds), stands in for the row and is marked
so in traits.md. The table's row, once written, takes its place.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import itertools
import json
import sys
from pathlib import Path

import numpy as np
from _cli_args import named_path

from gpdp.checkpoint import atomic_write, atomic_write_json, git_commit
from gpdp.collect import EXPERT
from gpdp.data import OfflineDataset
from gpdp.errors import GPDPError

LOW_TORSO = 0.9
TILTED = 0.9
RECOVERY_STEPS = 100
TRAITS = {
    "expert_falls": "expert episodes that fall",
    "saturated": "expert action components at the bounds",
    "action_spread": "expert action spread near a state",
    "low_torso": "states with the torso low",
    "tilted": "states with the torso tilted",
    "expert_low_torso": "expert states with the torso low",
    "expert_tilted": "expert states with the torso tilted",
    "expert_dips_recovered": "expert dips recovered from (per 100 episodes)",
    "expert_return_sd": "sd of expert returns",
    "expert_return": "mean expert return",
}
OUTCOMES = {"gpdp_shifted": "GPDP shifted average", "gpdp_recovered": "GPDP episodes walking again"}
TRAITS_FILE = "dataset-traits.json"


def dataset_traits(path: Path, neighbours: int = 16, queries: int = 4000, seed: int = 0,
                   low_torso: float = LOW_TORSO, tilted: float = TILTED,
                   recovery_steps: int = RECOVERY_STEPS) -> dict:
    from scipy.spatial import cKDTree

    ds = OfflineDataset.load(path)
    if ds.sources is None:
        raise GPDPError(f"{path} has no source labels (not a gpdp medium-expert dataset)")
    if ds.observations.shape[1] < 2:
        raise GPDPError(f"{path}: observations have {ds.observations.shape[1]} component(s); the torso's height "
                        "and pitch are observations 0 and 1")
    src_ep = ds.episode_sources()
    starts, ends = ds.episode_starts, ds.episode_ends
    terminated = ds.terminations[ends - 1].astype(bool)
    expert_ep = src_ep == EXPERT
    expert = ds.sources == EXPERT
    if expert_ep.sum() == 0 or expert.sum() <= neighbours:
        raise GPDPError(f"{path} has too few expert transitions for the traits")
    low = np.asarray(ds.metadata["action_low"], np.float32)
    high = np.asarray(ds.metadata["action_high"], np.float32)
    acts = 2.0 * (ds.actions[expert] - low) / (high - low) - 1.0
    obs = ds.observations
    height, pitch = obs[:, 0], obs[:, 1]
    dip = (height < low_torso) | (np.abs(pitch) > tilted)
    # an expert episode with a dip and at least recovery_steps more steps after its first dip, not ending in a fall
    recovered = 0
    for e in np.flatnonzero(expert_ep):
        d = np.flatnonzero(dip[starts[e]:ends[e]])
        if d.size and not terminated[e] and (ends[e] - starts[e]) - d[0] > recovery_steps:
            recovered += 1
    # action spread: the k nearest expert states of random expert states, in standardised observations
    eo = obs[expert].astype(np.float64)
    z = (eo - eo.mean(0)) / np.maximum(eo.std(0), 1e-6)
    rng = np.random.default_rng(seed)
    q = rng.choice(len(z), size=min(queries, len(z)), replace=False)
    _, idx = cKDTree(z).query(z[q], k=neighbours + 1)
    spread = float(np.mean(acts[idx[:, 1:]].std(axis=1)))  # the state itself left out
    returns = ds.episode_returns()[expert_ep]
    return {"hash": ds.content_hash()[:8], "transitions": len(ds), "expert_episodes": int(expert_ep.sum()),
            "expert_falls": float(terminated[expert_ep].mean()),
            "saturated": float(np.mean(np.abs(acts) > 0.99)), "action_spread": spread,
            "low_torso": float(np.mean(height < low_torso)), "tilted": float(np.mean(np.abs(pitch) > tilted)),
            "expert_low_torso": float(np.mean(height[expert] < low_torso)),
            "expert_tilted": float(np.mean(np.abs(pitch[expert]) > tilted)),
            "expert_dips_recovered": 100.0 * recovered / int(expert_ep.sum()),
            "expert_return_sd": float(returns.std(ddof=1)) if returns.size > 1 else 0.0,
            "expert_return": float(returns.mean()),
            "settings": {"neighbours": neighbours, "queries": int(q.size), "seed": seed, "low_torso": low_torso,
                         "tilted": tilted, "recovery_steps": recovery_steps}}


@functools.cache
def _all_orders(n: int) -> np.ndarray:
    return np.array(list(itertools.permutations(range(n))), np.int8)


def spearman(x, y, resamples: int = 100_000, seed: int = 0) -> tuple[float, float]:
    """Spearman's rho (ties take their mean rank) and its two-sided permutation p-value: exact over every
    permutation for up to 9 values (the t approximation gives p = 0 to any perfect ranking, even of 4 values),
    from `resamples` random permutations above that."""
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    norm = np.sqrt((rx ** 2).sum() * (ry ** 2).sum())
    rho = float(rx @ ry / norm)
    n = len(rx)
    if n <= 9:
        perms = _all_orders(n)
    else:
        rng = np.random.default_rng(seed)
        perms = np.argsort(rng.random((resamples, n)), axis=1)
    null = ry[perms] @ rx / norm
    return rho, float(np.mean(np.abs(null) >= abs(rho) - 1e-12))


def correlations(rows: list[dict]) -> dict:
    """Spearman's rank correlation of every trait with every outcome, over the datasets that have both."""
    out = {}
    for o in OUTCOMES:
        have = [r for r in rows if r.get(o) is not None]
        out[o] = {}
        for t in TRAITS:
            x = np.array([r["traits"][t] for r in have])
            y = np.array([r[o] for r in have])
            if len(have) < 4 or np.all(x == x[0]) or np.all(y == y[0]):
                out[o][t] = {"rho": None, "p": None, "n": len(have)}
                continue
            rho, p = spearman(x, y)
            out[o][t] = {"rho": float(rho), "p": float(p), "n": len(have)}
    return out


def best_predictor(corr: dict, outcome: str = "gpdp_shifted", level: float = 0.05) -> dict:
    """The trait with the largest |rho| for the outcome; it 'predicts' only if its p-value is below `level`
    divided by the number of traits (Bonferroni: every trait tried on the same few datasets)."""
    cands = {t: c for t, c in corr[outcome].items() if c["rho"] is not None}
    if not cands:
        return {"trait": None, "verdict": "too few datasets with both traits and results"}
    t = max(cands, key=lambda k: abs(cands[k]["rho"]))
    c = cands[t]
    threshold = level / len(TRAITS)
    ok = c["p"] < threshold
    return {"trait": t, "rho": c["rho"], "p": c["p"], "n": c["n"], "threshold": threshold, "predicts": ok,
            "verdict": (f"{TRAITS[t]} predicts best (rho {c['rho']:+.2f}, p {c['p']:.3g} < {threshold:.3g})" if ok
                        else f"none does: the strongest, {TRAITS[t]} (rho {c['rho']:+.2f}, p {c['p']:.3g}), does not "
                             f"pass p < {threshold:.3g} (0.05 over {len(TRAITS)} traits) on {c['n']} datasets")}


def _same_settings(saved: dict, settings: dict) -> bool:
    return all(saved.get(k) == v for k, v in settings.items())


def campaign_traits(folder: Path, settings: dict) -> tuple[dict | None, str]:
    """(traits, where from) of a task's dataset: computed from `folder/dataset.npz` when it is there (and saved
    as `folder/TRAITS_FILE`), else the saved ones if they were computed with these settings, else (None, why)."""
    path = folder / "dataset.npz"
    saved_path = folder / TRAITS_FILE
    if path.exists():
        tr = dataset_traits(path, settings["neighbours"], settings["queries"], low_torso=settings["low_torso"],
                            tilted=settings["tilted"], recovery_steps=settings["recovery_steps"])
        with contextlib.suppress(OSError, ValueError):  # the same traits again: the committed file stays as it is
            saved = json.loads(saved_path.read_text())
            if saved.get("traits") == tr and saved.get("settings") == settings:
                return tr, str(path)
        atomic_write_json(saved_path, {"kind": "gpdp-dataset-traits", "git_commit": git_commit(),
                                       "dataset": str(path), "settings": settings, "traits": tr})
        return tr, str(path)
    if not saved_path.exists():
        return None, f"no dataset at {path} and no saved traits"
    try:
        saved = json.loads(saved_path.read_text())
        tr, saved_settings = saved["traits"], saved["settings"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise GPDPError(f"cannot read the saved traits {saved_path}: {exc}") from exc
    if not set(TRAITS) <= set(tr):
        return None, (f"{saved_path} lacks traits added since it was written "
                      f"({', '.join(sorted(set(TRAITS) - set(tr)))}) and the dataset is not here to compute them")
    if not _same_settings(saved_settings, settings):
        return None, (f"{saved_path} was computed with other settings ({saved_settings}) and the dataset is not "
                      "here to compute them again")
    return tr, f"{saved_path} (saved traits of dataset {tr['hash']})"


def trained_on_hashes(folder: Path) -> dict[str, str]:
    """{run folder: the hash of the dataset it trained on} for the task's GPDP runs (their config.json)."""
    out = {}
    for cfg in sorted((folder / "runs").glob("gpdp-seed*/config.json")):
        try:
            h = json.loads(cfg.read_text()).get("dataset_hash")
        except (OSError, ValueError) as exc:
            raise GPDPError(f"cannot read {cfg}: {exc}") from exc
        if h:
            out[str(cfg.parent)] = h
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


FORMAT = {"expert_falls": _pct, "saturated": _pct, "action_spread": lambda x: f"{x:.3f}", "low_torso": _pct,
          "tilted": _pct, "expert_low_torso": _pct, "expert_tilted": _pct,
          "expert_dips_recovered": lambda x: f"{x:.1f}", "expert_return_sd": lambda x: f"{x:.0f}",
          "expert_return": lambda x: f"{x:.0f}"}


def markdown(rows: list[dict], corr: dict | None, best: dict | None, settings: dict) -> str:
    md = ["# What in the data teaches recovery: dataset traits against GPDP under the failure", "",
          "Written by `python experiments/recipe_traits.py` (definitions in its docstring; height below "
          f"{settings['low_torso']}, pitch beyond {settings['tilted']} rad, a dip recovered from when the episode "
          f"runs {settings['recovery_steps']} more steps without falling; action spread over the "
          f"{settings['neighbours']} nearest expert states of {settings['queries']} random expert states).", "",
          "| dataset | hash | " + " | ".join(TRAITS.values()) + " | " + " | ".join(OUTCOMES.values()) + " |",
          "|---|---|" + "---:|" * (len(TRAITS) + len(OUTCOMES))]
    for r in rows:
        outs = " | ".join("-" if r.get(o) is None else (f"{r[o]:.0f}" if o == "gpdp_shifted" else
                                                         f"{r[o]}/{r['episodes']}") for o in OUTCOMES)
        mark = " (control)" if r.get("gpdp_source") not in (None, "table") else ""
        md.append(f"| {r['name']}{mark} | {r['traits']['hash']} | " +
                  " | ".join(FORMAT[t](r["traits"][t]) for t in TRAITS) + f" | {outs} |")
    if any(r.get("gpdp_source") not in (None, "table") for r in rows):
        md += ["", "(control): GPDP's numbers from the task's control evaluation (`control/gpdp-shifted.json`: the "
               "same run, protocol and 30 episode seeds as its table's), as the table waits for another run."]
    if corr is not None:
        md += ["", "Spearman's rank correlation over the datasets (rho, two-sided permutation p, exact up to 9 "
               "datasets):", "",
               "| trait | " + " | ".join(f"{v}: rho (p)" for v in OUTCOMES.values()) + " |",
               "|---|" + "---:|" * len(OUTCOMES)]
        for t, name in TRAITS.items():
            cells = []
            for o in OUTCOMES:
                c = corr[o][t]
                cells.append("-" if c["rho"] is None else f"{c['rho']:+.2f} ({c['p']:.2g})")
            md.append(f"| {name} | " + " | ".join(cells) + " |")
        md += ["", f"Which trait predicts GPDP's shifted average: {best['verdict']}."]
    md += ["", f"Written at commit {(git_commit() or '?')[:7]}."]
    return "\n".join(md) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    have = [r for r in rows if r.get("gpdp_shifted") is not None]
    recipes = sorted({r["recipe"] for r in have})
    colours = dict(zip(recipes, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    cols = 3
    nrows = -(-len(TRAITS) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 2.8 * nrows), squeeze=False)
    for ax, (t, name) in zip(axes.ravel(), TRAITS.items(), strict=False):
        for recipe in recipes:
            mine = [r for r in have if r["recipe"] == recipe]
            ax.scatter([r["traits"][t] for r in mine], [r["gpdp_shifted"] for r in mine], color=colours[recipe],
                       label=recipe, s=22)
        ax.set_xlabel(name, fontsize=8)
        ax.set_ylabel("GPDP shifted", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(TRAITS):]:
        ax.axis("off")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweep", type=Path, default=Path("results/walker2d-v5-recipes/sweep.toml"))
    p.add_argument("--results", type=Path, default=None,
                   help="the campaign table's results.json (default: beside the sweep file)")
    p.add_argument("--dataset", action="append", metavar="NAME=PATH", type=named_path("NAME=PATH"),
                   help="traits of these datasets instead of the campaign's (repeatable; no correlations)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: the sweep file's folder)")
    p.add_argument("--neighbours", type=int, default=16)
    p.add_argument("--queries", type=int, default=4000)
    p.add_argument("--low-torso", type=float, default=LOW_TORSO)
    p.add_argument("--tilted", type=float, default=TILTED)
    p.add_argument("--recovery-steps", type=int, default=RECOVERY_STEPS)
    args = p.parse_args(argv)
    if args.neighbours < 1 or args.queries < 1 or args.recovery_steps < 1:
        print("recipe_traits: error: --neighbours, --queries and --recovery-steps must be positive", file=sys.stderr)
        return 2
    out = args.out or args.sweep.parent
    settings = {"neighbours": args.neighbours, "queries": args.queries, "low_torso": args.low_torso,
                "tilted": args.tilted, "recovery_steps": args.recovery_steps}
    try:
        if args.dataset:
            entries = []
            for name, f in args.dataset:
                entries.append({"name": name, "recipe": "-", "path": f})
            table = {}
        else:
            from recipes_table import campaign_tasks, control_gpdp

            entries = [{"name": t["label"], "recipe": t["recipe"], "path": t["folder"] / "dataset.npz"}
                       for t in campaign_tasks(args.sweep)]
            results = args.results or args.sweep.parent / "results.json"
            table = {}
            if results.exists():
                try:
                    table = {r["label"]: r for r in json.loads(results.read_text())["tasks"]}
                except (OSError, ValueError, KeyError) as exc:
                    raise GPDPError(f"cannot read the campaign table {results}: {exc}") from exc
        rows = []
        for e in entries:
            if args.dataset:
                if not e["path"].exists():
                    raise GPDPError(f"no dataset at {e['path']}")
                tr = dataset_traits(e["path"], args.neighbours, args.queries, low_torso=args.low_torso,
                                    tilted=args.tilted, recovery_steps=args.recovery_steps)
                source = str(e["path"])
            else:
                tr, source = campaign_traits(e["path"].parent, settings)
                if tr is None:
                    print(f"recipe_traits: {e['name']} left out: {source}", file=sys.stderr)
                    continue
            r = table.get(e["name"])
            if not args.dataset:
                for run, trained_on in trained_on_hashes(e["path"].parent).items():
                    if not trained_on.startswith(tr["hash"]):
                        raise GPDPError(f"{e['name']}: the traits are of dataset {tr['hash']} ({source}) but {run} "
                                        f"trained on dataset {trained_on[:8]}: make the runs and the traits from "
                                        "the same dataset")
            outcome = {"gpdp_shifted": None, "gpdp_recovered": None, "episodes": None, "gpdp_source": None}
            if r is not None:
                outcome = {"gpdp_shifted": r["algorithms"]["GPDP"]["all"]["shifted"]["average"],
                           "gpdp_recovered": r["gpdp_recovery"]["recovered"],
                           "episodes": r["gpdp_recovery"]["episodes"], "gpdp_source": "table"}
            elif not args.dataset:
                c = control_gpdp(e["path"].parent)
                if c is not None:
                    outcome = {"gpdp_shifted": c["average"], "gpdp_recovered": c["recovered"],
                               "episodes": c["episodes"], "gpdp_source": c["source"]}
            rows.append({"name": e["name"], "recipe": e["recipe"], "dataset": source, "traits": tr, **outcome})
        if not rows:
            raise GPDPError("none of the campaign's datasets is there yet (gpdp sweep makes them)")
    except GPDPError as exc:
        print(f"recipe_traits: error: {exc}", file=sys.stderr)
        return 2
    corr = None if args.dataset else correlations(rows)
    best = None if corr is None else best_predictor(corr)
    text = markdown(rows, corr, best, {**settings, "queries": rows[0]["traits"]["settings"]["queries"]})
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "traits.md", lambda fh: fh.write(text), mode="w")
    atomic_write_json(out / "traits.json", {"kind": "gpdp-recipe-traits", "git_commit": git_commit(),
                                            "settings": settings, "rows": rows, "correlations": corr,
                                            "best_predictor": best})
    if any(r["gpdp_shifted"] is not None for r in rows):
        plot(rows, out / "fig_traits.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main())
