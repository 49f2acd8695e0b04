"""What the shared start state does: how far the test episodes stray from the dataset and from the GP's trajectory.

For each pipeline (ours: our SAC, its dataset from ten-start-state episodes, tests from the protocol's ten start
states; the authors': their SAC recipe, a dataset whose every episode starts from seed 2203, tests from seed
2203), runs GPDP and SAC-D for 10 episodes per condition and, at every step t of every episode, measures

- d_data(t): the distance from the agent's state to the nearest of the dataset's 1e6 states;
- d_gp(t): the distance to the nearest state of the GP's training trajectory (the best episode, eq. 11's
  inputs), and d_gp_same(t) to that trajectory's state at the same step t;

all in the dataset's standardised coordinates (each observation dimension divided by its standard deviation
over the dataset, so joint angles and velocities weigh alike; the GP's own length-scale is not applied). It
reports the means per phase (before the failure, during it, after it) and how many GPDP test episodes repeat
SAC-D's return to the cent from the same start state (the paper's GPDP normal maximum equals its SAC-D's).

    python experiments/start_state_distance.py --out results/walker2d-v5-authors/start-state

Needs both datasets on disk: results/walker2d-v5-authors/dataset.npz (`gpdp sweep
results/walker2d-v5-authors/sweep.toml`) and results/walker2d-v5-hours/dataset.npz (`gpdp collect dataset
--policy Walker2d-v5 --size 1000000 --seed 0 --out results/walker2d-v5-hours/dataset.npz`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

# name: (dataset, GPDP run, profile, SAC-D spec, episode seeds)
PIPELINES = {
    "ours": ("results/walker2d-v5-hours/dataset.npz", "results/walker2d-v5-hours/runs/gpdp-seed0", "recommended",
             "sac-d:Walker2d-v5", "protocol"),
    "authors": ("results/walker2d-v5-authors/dataset.npz", "results/walker2d-v5-authors/runs/gpdp-authors-seed0",
                "authors", "sac-d:Walker2d-v5@authors", "authors"),
    # the authors' dataset and start state, our recommended GPDP trained on it
    "authors-recommended": ("results/walker2d-v5-authors/dataset.npz",
                                  "results/walker2d-v5-authors/runs/gpdp-seed0", "recommended",
                                  "sac-d:Walker2d-v5@authors", "authors"),
}
ENV = "Walker2d-v5"


def phases(shift) -> dict[str, slice]:
    a, b = shift.first_step, shift.first_step + shift.num_steps
    return {"before": slice(0, a), "during": slice(a, b), "after": slice(b, None)}


def rollouts(policy, condition: str, episodes: int, episode_seeds: str):
    from gpdp.envs import default_shift
    from gpdp.evaluation import episode_seed, run_episodes

    shift = default_shift(ENV) if condition == "shifted" else None
    if hasattr(policy, "seed"):
        policy.seed(0)
    seeds = [episode_seed(n, 0, episode_seeds) for n in range(episodes)]
    return run_episodes(policy, ENV, seeds, shift=shift, progress=False, record_observations=True)


_JITTED: dict = {}


def _block_min():
    """jit((q, p, |p|^2) -> min and argmin over p of |p|^2 - 2 q.p), compiled once per process."""
    if "block_min" not in _JITTED:
        import jax
        import jax.numpy as jnp

        def block_min(q, p, pn):
            d2 = pn[None, :] - 2.0 * (q @ p.T)
            return jnp.min(d2, axis=1), jnp.argmin(d2, axis=1)

        _JITTED["block_min"] = jax.jit(block_min)
    return _JITTED["block_min"]


def nearest_distance(queries: np.ndarray, points: np.ndarray, block: int = 1000, chunk: int = 100_000) -> np.ndarray:
    """Exact Euclidean distance from each query to its nearest point: the candidate by float32 matrix products
    (|p|^2 - 2 q.p, jitted blockwise), then its distance again in float64, so that a state that is in the
    dataset has distance 0. (A k-d tree is slower than this in 17 dimensions.)"""
    block_min = _block_min()
    p32 = points.astype(np.float32)
    pn = np.einsum("ij,ij->i", p32, p32)
    pad = -len(points) % chunk  # equal chunks, one compilation: padding rows are placed far away
    p32 = np.concatenate([p32, np.full((pad, p32.shape[1]), 1e6, np.float32)])
    pn = np.concatenate([pn, np.full(pad, 1e30, np.float32)])
    out = np.empty(len(queries))
    for i in range(0, len(queries), block):
        q = np.zeros((block, queries.shape[1]), np.float32)
        n = min(block, len(queries) - i)
        q[:n] = queries[i:i + n]
        best, arg = np.full(block, np.inf, np.float32), np.zeros(block, np.int64)
        for j in range(0, len(p32), chunk):
            v, a = (np.asarray(x) for x in block_min(q, p32[j:j + chunk], pn[j:j + chunk]))
            better = v < best
            best[better], arg[better] = v[better], a[better] + j
        out[i:i + n] = np.linalg.norm(queries[i:i + n] - points[arg[:n]], axis=1)
    return out


def every_kth(z: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    """nearest_distance at steps 0, k, 2k, ... (NaN elsewhere)."""
    d = np.full(len(z), np.nan)
    d[::k] = nearest_distance(z[::k], points)
    return d


def measure(name: str, episodes: int, every: int) -> dict:
    from gpdp.agents.gpdp import GPDPConfig
    from gpdp.data import OfflineDataset
    from gpdp.envs import ActuatorFailureConfig
    from gpdp.errors import GPDPError
    from gpdp.policies import load_policy
    from gpdp.profiles import sampler_options

    ds_path, run, profile, sac_spec, episode_seeds = PIPELINES[name]
    if not Path(ds_path).exists():
        raise GPDPError(f"{ds_path} is missing: see this script's docstring for the command that makes it")
    ds = OfflineDataset.load(ds_path)
    obs = np.asarray(ds.observations, dtype=np.float64)
    scale = obs.std(axis=0) + 1e-8
    data_z = obs / scale
    g = np.load(Path(run) / "guidance.npz")  # the GP's inputs: the best episode's states, maybe standardised
    gp_x = np.asarray(g["x"], dtype=np.float64)
    if bool(g["standardized"]):
        gp_x = gp_x * g["state_std"] + g["state_mean"]
    gp_z = gp_x / scale
    sampling = sampler_options(profile, GPDPConfig)
    agents = {"GPDP": load_policy(f"gpdp:{run}", ENV, **sampling), "SAC-D": load_policy(sac_spec, ENV)}
    out = {"dataset": ds_path, "run": run, "profile": profile, "sac": sac_spec, "episode_seeds": episode_seeds,
           "dataset_distinct_first_observations": int(len(np.unique(obs[ds.episode_starts], axis=0))),
           "conditions": {}}
    windows = phases(ActuatorFailureConfig())
    for condition in ("normal", "shifted"):
        per_agent = {}
        returns = {}
        for agent, policy in agents.items():
            eps = rollouts(policy, condition, episodes, episode_seeds)
            returns[agent] = [e.total_return for e in eps]
            d_data, d_gp, d_same = [], [], []
            for e in eps:
                z = e.observations / scale
                d_data.append(every_kth(z, data_z, every))
                d_gp.append(nearest_distance(z, gp_z))
                m = min(len(z), len(gp_x))
                d_same.append(np.linalg.norm(z[:m] - gp_x[:m] / scale, axis=1))
            rec = {"returns": returns[agent], "lengths": [e.length for e in eps],
                   "first_step_d_data": [float(d[0]) for d in d_data],
                   "first_step_d_gp_same": [float(d[0]) for d in d_same]}
            for label, series in (("d_data", d_data), ("d_gp", d_gp), ("d_gp_same", d_same)):
                rec[label] = {ph: _mean_over(series, w) for ph, w in windows.items()}
                rec[label]["all"] = float(np.nanmean(np.concatenate(series)))
                rec[label + "_per_step"] = _per_step(series)
            per_agent[agent] = rec
        sac = returns["SAC-D"]
        repeats = [abs(round(g, 2) - round(s, 2)) < 0.005 for g, s in zip(returns["GPDP"], sac, strict=True)]
        per_agent["GPDP repeats SAC-D's return (to the cent, same start state)"] = int(sum(repeats))
        out["conditions"][condition] = per_agent
        print(f"{name} / {condition}: " + "; ".join(
            f"{a} d_data {r['d_data']['all']:.2f} (before {r['d_data']['before']:.2f}, after "
            f"{r['d_data']['after']:.2f}), d_gp {r['d_gp']['all']:.2f}, return {np.mean(r['returns']):.0f}"
            for a, r in per_agent.items() if isinstance(r, dict)) + f"; repeats {int(sum(repeats))}", flush=True)
    return out


def _mean_over(series: list[np.ndarray], window: slice) -> float | None:
    parts = [s[window] for s in series if len(s[window])]
    return float(np.nanmean(np.concatenate(parts))) if parts else None


def _per_step(series: list[np.ndarray]) -> list[float]:
    """Mean over the episodes still running at each step."""
    n = max(len(s) for s in series)
    means = [np.nanmean(v) if np.isfinite(v := np.array([s[t] for s in series if len(s) > t])).any() else None
             for t in range(n)]
    return [None if m is None else round(float(m), 4) for m in means]


def write_outputs(results: dict, out: Path) -> None:
    from gpdp.checkpoint import atomic_write_bytes, atomic_write_json, provenance

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "distances.json", {"kind": "gpdp-start-state-distances", **provenance(),
                                               "pipelines": results})
    md = ["# Distance of the test states to the dataset and to the GP's trajectory", "",
          "`python experiments/start_state_distance.py --out " + str(out) + "` (10 episodes per condition, run "
          f"seed 0; d_data at every {results['settings']['d_data_every']}th step, the others at every step; "
          "distances in the dataset's standardised coordinates, mean over the steps of a phase and the episodes). "
          "d_data: nearest dataset state; d_gp: nearest state of the GP's trajectory; d_gp_same: that "
          "trajectory's state at the same step.", "",
          "| pipeline | condition | agent | return | d_data before / during / after | d_gp before / during / after "
          "| d_gp_same before / after | d_data at t=0 | GPDP episodes repeating SAC-D's return |",
          "|---|---|---|---:|---|---|---|---:|---:|"]

    def f(v):
        return "-" if v is None else f"{v:.2f}"

    for name, res in results.items():
        if name == "settings":
            continue
        for condition, per_agent in res["conditions"].items():
            rep = next(v for k, v in per_agent.items() if not isinstance(v, dict))
            for agent, r in per_agent.items():
                if not isinstance(r, dict):
                    continue
                dd, dg, ds_ = r["d_data"], r["d_gp"], r["d_gp_same"]
                md.append(f"| {name} ({res['episode_seeds']} seeds) | {condition} | {agent} | "
                          f"{np.mean(r['returns']):.1f} | {f(dd['before'])} / {f(dd['during'])} / {f(dd['after'])} | "
                          f"{f(dg['before'])} / {f(dg['during'])} / {f(dg['after'])} | {f(ds_['before'])} / "
                          f"{f(ds_['after'])} | {np.mean(r['first_step_d_data']):.2f} | "
                          f"{rep if agent == 'GPDP' else ''} |")
    prov = provenance()
    md += ["", f"Commit {prov['git_commit'][:7]}, {prov['machine']['cpus']} CPUs ({prov['machine']['processor']}).",
           ""]
    atomic_write_bytes(out / "distances.md", "\n".join(md).encode())
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, condition in zip(axes, ("normal", "shifted"), strict=True):
        for name, res in results.items():
            if name == "settings":
                continue
            r = res["conditions"][condition]["GPDP"]
            steps = [t for t, v in enumerate(r["d_data_per_step"]) if v is not None]
            ax.plot(steps, [r["d_data_per_step"][t] for t in steps], label=f"{name}: nearest dataset state", lw=1)
            ax.plot(r["d_gp_per_step"], label=f"{name}: nearest GP state", lw=1, ls="--")
        if condition == "shifted":
            ax.axvspan(301, 400, color="red", alpha=0.1)
        ax.set_title(f"GPDP, {condition}")
        ax.set_xlabel("step")
    axes[0].set_ylabel("distance (standardised)")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "distances.png", dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("results/walker2d-v5-authors/start-state"))
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--pipelines", default=",".join(PIPELINES))
    p.add_argument("--every", type=int, default=5, help="measure d_data at every k-th step (d_gp at every step)")
    a = p.parse_args()
    from gpdp.checkpoint import atomic_write_json

    results = {}
    for name in a.pipelines.split(","):  # each pipeline's record is kept, so an interrupted run resumes
        f = a.out / f"pipeline-{name}.json"
        if f.exists() and json.loads(f.read_text()).get("settings") == {"episodes": a.episodes, "every": a.every}:
            results[name] = json.loads(f.read_text())
            continue
        results[name] = {**measure(name, a.episodes, a.every), "settings": {"episodes": a.episodes, "every": a.every}}
        a.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(f, results[name])
    results["settings"] = {"episodes": a.episodes, "d_data_every": a.every}
    write_outputs(results, a.out)
    print(f"wrote {a.out}/distances.md")


if __name__ == "__main__":
    main()
