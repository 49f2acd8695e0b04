"""Statistics, the Table-1 layout and figures from evaluation records.

Statistics beyond the paper (which trained one agent per algorithm):
- `t_interval(x)`: the Student t 95 % interval of the mean of a handful of training-seed averages (mean +- t_{n-1}
  s / sqrt(n)); its coverage is 95 % for normal seed averages at any n >= 2 (the tests simulate n = 3 and 5).
  The percentile bootstrap of the mean is not used over seeds: with 3 seeds it can only return [lowest, highest]
  (resampling the lowest three times has probability 1/27 > 2.5 %), an interval that covers about 75 %;
- `bootstrap_ci(x)`: percentile bootstrap 95 % interval of the mean of x (Efron & Tibshirani 1993), used over the
  evaluation episodes of one training run (10-30 values);
- `probability_of_improvement(x, y)`: P(X > Y) = 1/(n m) sum_ij [x_i > y_j] + 1/2 [x_i = y_j], the
  Mann-Whitney form used by rliable (Agarwal et al. 2021) for one task, over training runs when both sides have
  several, and over evaluation episodes (labelled so) when a side is one run;
- `paired_difference(x, y)`: GPDP against its own networks without guidance, seed by seed (the same runs): the
  mean difference with its t interval, and the share of seeds where the guided policy is higher.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from gpdp.envs import ActuatorFailureConfig
from gpdp.errors import GPDPError
from gpdp.records import phase_sums

PAPER_TABLE1 = {  # docs/protocol.md (Walker2d, 10 episodes)
    "SAC-S": {"normal": (4580.59, 5170.57), "shifted": (1899.57, 2518.87)},
    "SAC-D": {"normal": (5367.99, 5367.99), "shifted": (1982.94, 1982.94)},
    "D-QL": {"normal": (5325.85, 5362.50), "shifted": (1763.53, 1893.16)},
    "GPDP": {"normal": (5301.57, 5367.99), "shifted": (2357.63, 4225.14)},
}
# "D-QL (selected on test)": the authors' model selection (the snapshot with the best normal return on the test
# episodes), shown beside D-QL only when asked for; it is no baseline of the claims: it has seen the test set
DQL_SELECTED = "D-QL (selected on test)"
ALGORITHMS = ("SAC-S", "SAC-D", "D-QL", DQL_SELECTED, "GPDP", "Diffusion (no guidance)")
BASELINES = ("SAC-S", "SAC-D", "D-QL")


def bootstrap_ci(x, level: float = 0.95, num_resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean; a single value gives a zero-width interval."""
    x = np.asarray(x, np.float64)
    if x.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(num_resamples, x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def t_interval(x, level: float = 0.95) -> tuple[float, float]:
    """Student t interval of the mean of x (n >= 2 values, e.g. one average per training seed)."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    if x.size < 2:
        raise ValueError("t_interval needs at least two values")
    half = stats.t.ppf(0.5 + level / 2, df=x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    return float(x.mean() - half), float(x.mean() + half)


def paired_difference(x, y, level: float = 0.95) -> dict[str, Any]:
    """x_i - y_i over pairs (the same training seed with and without guidance): mean, t interval (n >= 2), and the
    share of pairs with x_i > y_i (ties count one half)."""
    d = np.asarray(x, np.float64) - np.asarray(y, np.float64)
    if d.size == 0:
        raise ValueError("paired_difference needs at least one pair")
    out = {"pairs": int(d.size), "mean": float(d.mean()), "share_above": float(np.mean((d > 0) + 0.5 * (d == 0)))}
    if d.size >= 2:
        out["ci95"] = t_interval(d, level)
    return out


def probability_of_improvement(x, y) -> float:
    """P(X > Y) with ties counting one half, over all pairs (x_i, y_j)."""
    x = np.asarray(x, np.float64)[:, None]
    y = np.asarray(y, np.float64)[None, :]
    if x.size == 0 or y.size == 0:
        raise ValueError("probability_of_improvement needs values on both sides")
    return float(np.mean((x > y) + 0.5 * (x == y)))


def aggregate(runs: list[dict]) -> dict[str, Any]:
    """runs: one condition record per training seed -> mean/CI across seeds, and pooled episode stats."""
    avgs = [r["average"] for r in runs]
    maxs = [r["maximum"] for r in runs]
    episodes = [e["return"] for r in runs for e in r["episodes"]]
    out = {"runs": len(runs), "run_averages": avgs, "run_maxima": maxs, "average": float(np.mean(avgs)),
           "maximum": float(np.mean(maxs)), "best_episode": float(np.max(episodes)),
           "std_over_episodes": float(np.std(episodes))}
    if len(runs) >= 2:
        out["ci95"] = t_interval(avgs)
        out["ci_over"] = "training seeds"
        out["ci_method"] = f"Student t over {len(runs)} training-seed averages"
        out["seed_range"] = (float(np.min(avgs)), float(np.max(avgs)))
    else:
        out["ci95"] = bootstrap_ci(episodes)
        out["ci_over"] = "evaluation episodes (one training run)"
        out["ci_method"] = f"percentile bootstrap over {len(episodes)} evaluation episodes"
    return out


CLAIM2_WITHIN = 0.05  # claim (2): GPDP's normal average at most this fraction below the best baseline's


def claims(agg: dict[str, dict[str, dict]]) -> list[dict]:
    """The paper's three claims, checked on the across-seed averages."""
    out = []
    g = agg.get("GPDP")
    if not g:
        return out
    base = [b for b in BASELINES if b in agg]
    if base and "shifted" in g:
        best = max(agg[b]["shifted"]["average"] for b in base)
        out.append({"claim": "(1) GPDP above every baseline's average under the shift",
                    "holds": g["shifted"]["average"] > best,
                    "detail": f"GPDP {g['shifted']['average']:.1f} vs best baseline {best:.1f}"})
    if base and "normal" in g:
        best_b = max(base, key=lambda b: agg[b]["normal"]["average"])
        best = agg[best_b]["normal"]["average"]
        out.append({"claim": "(2) GPDP within 5 % of the best baseline under normal conditions",
                    "holds": g["normal"]["average"] >= (1 - CLAIM2_WITHIN) * best,
                    "detail": f"GPDP {g['normal']['average']:.1f} vs {best_b} {best:.1f} "
                              f"({100 * (g['normal']['average'] / best - 1):+.1f} %)"})
    if "SAC-S" in agg and "normal" in g:
        s = agg["SAC-S"]["normal"]["average"]
        out.append({"claim": "(3) GPDP above SAC-S under normal conditions",
                    "holds": g["normal"]["average"] > s,
                    "detail": f"GPDP {g['normal']['average']:.1f} vs SAC-S {s:.1f}"})
    return out


def table1_markdown(agg: dict[str, dict[str, dict]], with_paper: bool = True) -> str:
    algos = [a for a in ALGORITHMS if a in agg]
    head = "| condition | statistic | " + " | ".join(algos) + " |"
    lines = [head, "|---|---|" + "---:|" * len(algos)]
    for cond, label in (("normal", "Normal"), ("shifted", "Distribution shift")):
        for stat, idx in (("average", 0), ("maximum", 1)):
            cells = []
            for a in algos:
                rec = agg[a].get(cond)
                if rec is None:
                    cells.append("")
                    continue
                cell = f"{rec[stat]:.1f}"
                if stat == "average":
                    lo, hi = rec["ci95"]
                    cell += f" [{lo:.0f}, {hi:.0f}]"
                if with_paper and a in PAPER_TABLE1:
                    cell += f" ({PAPER_TABLE1[a][cond][idx]:.1f})"
                cells.append(cell)
            lines.append(f"| {label} | {stat} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


POI_OTHERS = ("SAC-S", "SAC-D", "D-QL", "Diffusion (no guidance)")
POI_NOTES = {"seeds": "a plain number is rliable's P(X > Y) over training seeds",
             "episodes": "(episodes, vs one run): one side is one training run, so the pairs are evaluation "
                         "episodes (all seeds' episodes pooled on the other side)",
             "paired": "(paired): GPDP and its own networks without guidance, seed by seed: the share of seeds "
                       "where the guidance scores more, and the mean difference [95 % Student t interval]",
             "paired-episodes": "(paired): GPDP and its own networks without guidance on the same episode seeds, "
                                "episode by episode: the share of episodes where the guidance scores more, and the "
                                "mean difference [95 % Student t interval over episodes]"}


def poi_cell(records: dict[str, list[dict]], other: str, cond: str) -> tuple[str, str]:
    """One cell of `poi_markdown`: (text, kind), kind a key of POI_NOTES; ("", "") without that algorithm."""
    gpdp, recs = records.get("GPDP"), records.get(other)
    if not gpdp or not recs:
        return "", ""
    g_avgs = [r["conditions"][cond]["average"] for r in gpdp]
    b_avgs = [r["conditions"][cond]["average"] for r in recs]
    if other == "Diffusion (no guidance)" and len(recs) == len(gpdp) and len(gpdp) >= 2:
        pd = paired_difference(g_avgs, b_avgs)
        lo, hi = pd["ci95"]
        return f"{pd['share_above']:.2f} of seeds, {pd['mean']:+.0f} [{lo:+.0f}, {hi:+.0f}] (paired)", "paired"
    if other == "Diffusion (no guidance)" and len(recs) == len(gpdp) == 1 and (
            len(g_eps := [e["return"] for e in gpdp[0]["conditions"][cond]["episodes"]])
            == len(b_eps := [e["return"] for e in recs[0]["conditions"][cond]["episodes"]]) >= 2):
        pd = paired_difference(g_eps, b_eps)  # the same networks and episode seeds, with and without guidance
        lo, hi = pd["ci95"]
        return (f"{pd['share_above']:.2f} of episodes, {pd['mean']:+.0f} [{lo:+.0f}, {hi:+.0f}] (paired)",
                "paired-episodes")
    if len(recs) >= 2 and len(gpdp) >= 2:
        return f"{probability_of_improvement(g_avgs, b_avgs):.2f}", "seeds"
    g_eps = [e["return"] for r in gpdp for e in r["conditions"][cond]["episodes"]]
    b_eps = [e["return"] for r in recs for e in r["conditions"][cond]["episodes"]]
    return f"{probability_of_improvement(g_eps, b_eps):.2f} (episodes, vs one run)", "episodes"


def poi_notes(kinds: set[str]) -> str:
    """The legend of the cells of these kinds."""
    return "; ".join(POI_NOTES[k] for k in POI_NOTES if k in kinds) + "."


def poi_markdown(records: dict[str, list[dict]]) -> str:
    """P(GPDP > X) per condition: over training seeds where both sides have several runs; over evaluation episodes,
    marked `(episodes, vs one run)`, where one side is a single run (three values against one would only give
    0, 1/3, 2/3 or 1); and for GPDP's own unguided networks, paired by seed."""
    if "GPDP" not in records:
        return ""
    lines = ["| condition | " + " | ".join(f"P(GPDP > {b})" for b in POI_OTHERS) + " |",
             "|---|" + "---:|" * len(POI_OTHERS)]
    notes = set()
    for cond in ("normal", "shifted"):
        cells = [poi_cell(records, b, cond) for b in POI_OTHERS]
        notes |= {kind for _, kind in cells if kind}
        lines.append(f"| {cond} | " + " | ".join(text for text, _ in cells) + " |")
    return "\n".join(lines) + "\n\n" + poi_notes(notes)


def plot_shifted_rewards(records: dict[str, dict], path, shift: ActuatorFailureConfig | None = None,
                         episode: int = 0) -> None:
    """Paper Fig. 1 (right): per-step reward of one shifted episode per algorithm, the records' failure window
    shaded (or `shift`'s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shift = shift or condition_shift(list(records.values()))
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=120)
    ax.axvspan(shift.first_step, shift.first_step + shift.num_steps, color="tab:red", alpha=0.15,
               label=f"actuator failure (steps {shift.first_step}-{shift.first_step + shift.num_steps - 1})")
    for name, rec in records.items():
        ep = rec["episodes"][episode]
        r = np.asarray(ep["rewards"])
        ax.plot(np.arange(len(r)), r, lw=1.0, label=f"{name} (return {ep['return']:.0f})")
    ax.set_xlabel("environment step")
    ax.set_ylabel("reward")
    first = next(iter(records.values()))
    ax.set_title(f"Shifted condition, evaluation episode {episode} (reset seed {first['episodes'][episode]['seed']})")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_return_distributions(per_algo: dict[str, dict[str, list[float]]], path) -> None:
    """Returns of every evaluation episode, per algorithm and condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos = list(per_algo)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120, sharey=False)
    for ax, cond in zip(axes, ("normal", "shifted"), strict=True):
        data = [per_algo[a].get(cond, []) for a in algos]
        ax.boxplot(data, showfliers=False)
        rng = np.random.default_rng(0)
        for i, d in enumerate(data, start=1):
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(d)), d, s=8, alpha=0.6)
        ax.set_xticks(range(1, len(algos) + 1), [a.replace(" (no guidance)", "\n(no guidance)") for a in algos],
                      fontsize=7)
        ax.set_title(cond)
        ax.set_ylabel("episode return")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_learning_curve(progress_csv, path, title: str = "SAC on Walker2d-v5") -> None:
    """Evaluation return (mean and max over the periodic evaluation episodes) against environment steps."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(progress_csv) as f:
        rows = [r for r in csv.DictReader(f) if r.get("eval_return_mean")]
    steps = np.array([int(r["step"]) for r in rows])
    mean = np.array([float(r["eval_return_mean"]) for r in rows])
    std = np.array([float(r["eval_return_std"]) for r in rows])
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot(steps, mean, label="deterministic policy, mean of evaluation episodes")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.2, label="± std")
    train = [(int(r["step"]), float(r["train_return_mean"])) for r in rows if r.get("train_return_mean")]
    if train:
        ax.plot(*zip(*train, strict=True), lw=0.8, alpha=0.7, label="training episodes (stochastic), mean")
    one = [(int(r["step"]), float(r["eval_start_state_return"])) for r in rows if r.get("eval_start_state_return")]
    if one:  # runs since the authors' profile existed also evaluate from the single start state seed + 2203
        ax.plot(*zip(*one, strict=True), lw=0.9, ls="--", label="deterministic policy, one start state (seed + 2203)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def curves_markdown(points: list[dict]) -> str:
    """One row per (algorithm, training seed), one column per number of updates: normal / shifted average."""
    steps = sorted({p["updates"] for p in points})
    rows = {}
    for p in points:
        c = p["conditions"]
        rows.setdefault((p["algorithm"], p["training_seed"]), {})[p["updates"]] = (
            f"{c['normal']['average']:.0f} / {c['shifted']['average']:.0f}")
    lines = ["| algorithm | seed | " + " | ".join(f"{s // 1000}k" for s in steps) + " |",
             "|---|---:|" + "---:|" * len(steps)]
    for (algo, seed), cells in sorted(rows.items()):
        lines.append(f"| {algo} | {seed} | " + " | ".join(cells.get(s, "-") for s in steps) + " |")
    return "\n".join(lines)


def plot_curves(points: list[dict], path) -> None:
    """Average return against updates, per algorithm (colour) and training seed (thin lines), mean over seeds
    (thick), normal and shifted side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos = sorted({p["algorithm"] for p in points})
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    for ax, cond in zip(axes, ("normal", "shifted"), strict=True):
        for i, algo in enumerate(algos):
            color = f"C{i}"
            by_seed: dict[int, dict[int, float]] = {}
            for p in points:
                if p["algorithm"] == algo:
                    by_seed.setdefault(p["training_seed"], {})[p["updates"]] = p["conditions"][cond]["average"]
            for series in by_seed.values():
                xs = sorted(series)
                ax.plot(xs, [series[x] for x in xs], color=color, lw=0.7, alpha=0.5, marker=".")
            steps = sorted({x for s in by_seed.values() for x in s})
            mean = [np.mean([s[x] for s in by_seed.values() if x in s]) for x in steps]
            ax.plot(steps, mean, color=color, lw=2, label=f"{algo} ({len(by_seed)} seeds)")
        ax.set_title(cond)
        ax.set_xlabel("gradient updates")
        ax.set_ylabel("average return (10 episodes)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def condition_shift(conditions: list[dict]) -> ActuatorFailureConfig:
    """The failure the shifted-condition records were evaluated under (each record's own `shift`), so that a
    split or a shaded window follows the evaluation and not the default; records of several failures, or
    without one, are an error."""
    seen = {json.dumps(c.get("shift"), sort_keys=True) for c in conditions}
    if len(seen) != 1 or None in [c.get("shift") for c in conditions]:
        raise GPDPError(f"shifted records of {len(seen)} different failures (or none) cannot be split at one "
                        "failure window")
    d = conditions[0]["shift"]
    return ActuatorFailureConfig(joints=tuple(d["joints"]), first_step=d["first_step"], num_steps=d["num_steps"],
                                 ignore_termination=d.get("ignore_termination", True), value=d.get("value", 0.0))


def recovery_split(recs: list[dict], shift: ActuatorFailureConfig | None = None) -> dict[str, float | int]:
    """One algorithm's shifted episodes (all training seeds): mean return before, during and after the failure
    window (the records' own unless `shift` is given), the best episode's return after it, and how many
    episodes earn at least half their pre-failure reward rate afterwards (each over its own remaining steps)."""
    shift = shift or condition_shift([r["conditions"]["shifted"] for r in recs])
    a, b = shift.first_step, shift.first_step + shift.num_steps
    phases = [_phases(e, a, b) for r in recs for e in r["conditions"]["shifted"]["episodes"]]
    pre, during, post = (np.array([p[k] for p in phases]) for k in ("before", "during", "after"))
    again = np.array([p["walks_again"] for p in phases])
    return {"before": float(pre.mean()), "during": float(during.mean()), "after": float(post.mean()),
            "after_best": float(post.max()), "recovered": int(again.sum()), "episodes": len(phases)}


def _phases(episode: dict, a: int, b: int) -> dict:
    """An episode's phase sums at the window [a, b): those a compact record stored (summed in float64 from the
    rewards as evaluated) where they are at this window, else summed from its rewards."""
    stored = episode.get("phases")
    if stored is not None and list(stored["window"]) == [a, b]:
        return stored
    if "rewards" not in episode:
        raise GPDPError(f"this record keeps its episodes' phase sums at the failure window "
                        f"{stored['window'] if stored else '(none)'} only; read it with its reward traces "
                        f"(gpdp.records.read_record) to split it at [{a}, {b})")
    return phase_sums(episode["rewards"], a, b)


def recovery_markdown(records: dict[str, list[dict]], shift: ActuatorFailureConfig | None = None) -> str:
    """Shifted condition, per algorithm (mean over training seeds and episodes): the return before, during and
    after the failure window, and how many episodes earn at least half their pre-failure rate afterwards."""
    shift = shift or condition_shift([r["conditions"]["shifted"] for recs in records.values() for r in recs])
    a, b = shift.first_step, shift.first_step + shift.num_steps
    lines = [f"| algorithm | before (t < {a}) | during ({a} <= t < {b}) | after (t >= {b}) | after, best episode "
             "| episodes walking again |", "|---|---:|---:|---:|---:|---:|"]
    for algo, recs in records.items():
        r = recovery_split(recs, shift)
        lines.append(f"| {algo} | {r['before']:.0f} | {r['during']:.0f} | {r['after']:.0f} | {r['after_best']:.0f} | "
                     f"{r['recovered']}/{r['episodes']} |")
    return "\n".join(lines)
