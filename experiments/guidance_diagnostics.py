"""How much does GPDP's GP guidance act along the protocol's own trajectories?

Each agent is evaluated as `gpdp evaluate` does (all episodes of a condition in lock-step, one batched guided
policy call per time step, the same reset seeds), so its returns are the evaluation's. Beside every call the
script records, per episode and step: the GP posterior variance at the state relative to its prior sigma_p^2
(0: on the GP's data, the best episode; 1: far from it), the guidance weight Sigma_theta / max(var, Sigma_theta)
averaged over the reverse steps the sampler guides (eq. 6; the last, noise-free step only with
`guide_last_step`), how far the guided action is from the GP mean, and how far from the action the same networks
give unguided with the same noise (the guidance's own effect on the action; actions normalised to [-1, 1]).
Summaries per phase of the episode (before, during and after the actuator failure), and after the failure
split by whether the episode walks again (gpdp.records.phase_sums' rule).

    python experiments/guidance_diagnostics.py AGENT [AGENT ...] --episodes 30 --out-dir DIR
    P=results/walker2d-v5-paper-scale/avx512
    python experiments/guidance_diagnostics.py $P/authors-sac0/selected/step-0400000 \\
        $P/authors-sac0/runs/gpdp-seed0 --episodes 30 --records $P/authors-sac0/curve --out-dir $P/diagnostics

AGENT is a GPDP checkpoint folder with its guidance. `--out-dir` writes one JSON per agent and `table.md`;
`--out FILE` (one agent) writes its JSON alone. Where a protocol record of the same agent files lies beside it
(`--records`, e.g. the paper-scale curve folder), the returns are compared with it episode by episode.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from gpdp.agents.gpdp import GPDPPolicy, Guidance, guidance_variances, guidance_weight
from gpdp.checkpoint import atomic_write, atomic_write_json, machine, read_json
from gpdp.envs import default_shift
from gpdp.errors import GPDPError
from gpdp.evaluation import episode_seed, run_episodes
from gpdp.records import phase_sums

MEASURES = ("var_ratio", "weight", "dist_to_gp_mean", "dist_to_unguided")


class Recorder:
    """The guided policy as evaluation calls it, recording the guidance's reach at every call. The unguided
    networks are called with the same key and step count, so the two actions differ by the guidance alone."""

    def __init__(self, guided: GPDPPolicy, plain: GPDPPolicy, signal_variance: float,
                 guide_at: tuple[int, int | None] = (0, None)):
        self.guided, self.plain = guided, plain
        self.guide_at = guide_at  # the episode steps [first, end) that act guided; the others act unguided
        cfg, schedule = guided.agent.config, guided.agent.schedule
        sig = np.asarray(guidance_variances(schedule, cfg))
        self.sigmas = sig if cfg.guide_last_step else sig[1:]  # the reverse steps the sampler guides
        self.sp2 = signal_variance
        self.half = 0.5 * (guided.high - guided.low)
        self.steps: list[dict[str, np.ndarray]] = []

    def seed(self, seed: int) -> None:
        self.guided.seed(seed)
        self.plain.seed(seed)
        self.steps = []

    def act(self, observations: np.ndarray) -> np.ndarray:
        a = self.guided.act(observations)
        a_plain = self.plain.act(observations)
        mu, var = self.guided.gp_posterior(observations)
        weights = [np.asarray(guidance_weight(var, s, self.sp2, self.guided.config.guidance_mode))
                   for s in self.sigmas]
        a_n = (a - self.guided.low) / self.half - 1.0
        self.steps.append({"var_ratio": var / self.sp2, "weight": np.mean(weights, axis=0),
                           "dist_to_gp_mean": np.linalg.norm(a_n - mu, axis=1),
                           "dist_to_unguided": np.linalg.norm((a - a_plain) / self.half, axis=1)})
        first, end = self.guide_at
        t = len(self.steps) - 1
        return a if first <= t and (end is None or t < end) else a_plain


def parse_guide_at(text: str) -> tuple[int, int | None]:
    """FIRST:END (either side may be empty) -> the steps [FIRST, END) of each episode that act guided."""
    first, sep, end = text.partition(":")
    try:
        window = (int(first) if first else 0, int(end) if end else None)
    except ValueError:
        window = None
    if not sep or window is None or window[0] < 0 or (window[1] is not None and window[1] <= window[0]):
        raise GPDPError(f"--guide-at takes FIRST:END, steps of the episode with FIRST < END (e.g. 0:400 or 400:), "
                        f"got {text!r}")
    return window


def _phase_of(t: np.ndarray, window: tuple[int, int] | None) -> np.ndarray:
    if window is None:
        return np.full(t.shape, "all", dtype=object)
    a, b = window
    return np.where(t < a, "before", np.where(t < b, "during", "after")).astype(object)


def _summary(values: dict[str, list[np.ndarray]]) -> dict:
    if not values["var_ratio"]:
        return {"steps": 0}
    v = {k: np.concatenate(x) for k, x in values.items()}
    return {"steps": int(len(v["var_ratio"])), **{k: float(np.mean(v[k])) for k in MEASURES},
            "frac_var_ratio_above_0.5": float(np.mean(v["var_ratio"] > 0.5))}


def run(path: str | Path, episodes: int, mode: str | None = None, variance: str | None = None,
        env_id: str | None = None, seed: int = 0, guide_at: tuple[int, int | None] = (0, None)) -> dict:
    """`guide_at`: the steps [first, end) of each episode where the agent acts guided, unguided elsewhere (an
    intervention; the default guides every step, as the agent acts)."""
    path = Path(path)
    meta = read_json(path / "agent.json", "agent record")
    env_id = env_id or meta.get("env_id", "Walker2d-v5")
    guided = GPDPPolicy.load(path, guidance=True, seed=seed, guidance_mode=mode, sampler_variance=variance)
    plain = GPDPPolicy.load(path, guidance=False, seed=seed, sampler_variance=variance)
    guidance = Guidance.load(path / "guidance.npz")
    rec = Recorder(guided, plain, float(guidance.gp.hyper.signal_variance), guide_at)
    out: dict = {"kind": "gpdp-guidance-diagnostics", "agent": str(path), "env_id": env_id,
                 "trained_steps": meta.get("trained_steps"), "params_hash": meta.get("params_hash"),
                 "agent_files": {f: hashlib.sha256((path / f).read_bytes()).hexdigest()
                                 for f in ("agent.json", "agent.msgpack", "guidance.npz")},
                 "sampler": guided.sampler_settings(), "signal_variance": rec.sp2,
                 "guided_step_variances": rec.sigmas.tolist(), "episodes": episodes, "seed": seed,
                 "guide_at": list(guide_at),
                 "guidance": guidance.summary(), "conditions": {}}
    t0 = time.perf_counter()
    for cond in ("normal", "shifted"):
        shift = default_shift(env_id) if cond == "shifted" else None
        seeds = [episode_seed(n, seed) for n in range(episodes)]
        rec.seed(seed)
        results = run_episodes(rec, env_id, seeds, shift=shift, progress=False, desc=cond)
        window = (shift.first_step, shift.first_step + shift.num_steps) if shift else None
        eps = []
        pooled: dict[str, dict[str, list[np.ndarray]]] = {}
        for i, res in enumerate(results):
            steps = res.length
            t = np.arange(steps)
            per = {k: np.array([s[k][i] for s in rec.steps[:steps]], np.float64) for k in MEASURES}
            phases = _phase_of(t, window)
            ep = {"seed": res.seed, "return": res.total_return, "length": steps}
            if window is not None:
                ep["phases"] = phase_sums(res.rewards, *window)
            ep["means"] = {ph: {k: float(np.mean(per[k][phases == ph])) for k in MEASURES}
                           for ph in dict.fromkeys(phases)}
            eps.append(ep)
            walks = ep.get("phases", {}).get("walks_again")
            for ph in dict.fromkeys(phases):
                keys = [ph] + ([f"after, walks again: {'yes' if walks else 'no'}"] if ph == "after" else [])
                for key in keys:
                    bucket = pooled.setdefault(key, {k: [] for k in MEASURES})
                    for k in MEASURES:
                        bucket[k].append(per[k][phases == ph])
        rets = np.array([e["return"] for e in eps])
        out["conditions"][cond] = {
            "average": float(rets.mean()), "episodes": eps, "shift": shift.to_dict() if shift else None,
            "walks_again": (sum(bool(e["phases"]["walks_again"]) for e in eps) if window else None),
            "summary": {k: _summary(v) for k, v in pooled.items()}}
    out["evaluated"] = {"machine": machine(), "seconds": round(time.perf_counter() - t0, 1)}
    return out


def compare_with_record(diag: dict, records: Path) -> dict | None:
    """The diagnostic's returns against a protocol record of the same agent files in `records` (a
    paper_scale curve folder), episode by episode: the guided record where every step acts guided, the unguided
    one where none does (`guide_at` past the episodes' end); None when there is none, or for an intervention."""
    policy = {"guided at every step": "gpdp", "unguided at every step": "diffusion"}.get(_variant(diag))
    if policy is None:
        return None
    for f in sorted(records.glob(f"*-{policy}.json")):
        rec = json.loads(f.read_text())
        files = (rec.get("evaluated_on") or {}).get("agent_files") or {}
        if files != diag["agent_files"] or rec.get("episode_seeds") != "protocol":
            continue
        out = {"record": str(f), "machine": rec["evaluated"]["machine"]}
        for cond, c in diag["conditions"].items():
            theirs = {e["seed"]: e["return"] for e in rec["conditions"][cond]["episodes"]}
            same = [abs(e["return"] - theirs[e["seed"]]) < 1e-6 for e in c["episodes"] if e["seed"] in theirs]
            out[cond] = {"episodes": len(same), "same_return": int(sum(same)),
                         "record_average": float(np.mean([theirs[e["seed"]] for e in c["episodes"]
                                                          if e["seed"] in theirs]))}
        return out
    return None


def label(diag: dict) -> str:
    """The agent as tables name it: its task folder (the one above runs/ or selected/) and its updates."""
    parts = Path(diag["agent"]).parts
    up = [i for i, p in enumerate(parts) if p in ("runs", "selected", "snapshots")]
    task = parts[up[0] - 1] if up and up[0] > 0 else parts[-1]
    first, end = diag.get("guide_at", (0, None))
    how = "" if (first, end) == (0, None) else (f", guided at steps {first}-{end - 1}" if end is not None else
                                                f", guided from step {first}")
    return f"{task}, {diag['trained_steps']:,} updates{how}"


def table(diags: list[dict], command: str) -> str:
    rows = ["# Where GPDP's guidance acts", "",
            f"`{command}` (experiments/guidance_diagnostics.py). Each agent evaluated as the protocol does "
            f"({diags[0]['episodes']} episodes per condition, the protocol's reset seeds, one batched guided call per "
            "step); per step: var/sp2 = the GP posterior variance at the state over its prior (0 on the GP's data, "
            "1 far from it), w = the guidance weight averaged over the guided reverse steps, |a-a_u| = the distance "
            "of the guided action from the unguided networks' action with the same noise (actions in [-1, 1]^d), "
            "|a-mu| = from the GP mean. Means over the steps of each phase, pooled over episodes.", "",
            "| agent | condition, phase | steps | var/sp2 | share var/sp2 > 0.5 | w | \\|a-a_u\\| | \\|a-mu\\| |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    for d in diags:
        for cond, c in d["conditions"].items():
            for ph, s in c["summary"].items():
                if not s["steps"]:
                    continue
                rows.append(f"| {label(d)} | {cond}, {ph} | {s['steps']} | {s['var_ratio']:.3f} | "
                            f"{s['frac_var_ratio_above_0.5']:.2f} | {s['weight']:.3f} | {s['dist_to_unguided']:.3f} | "
                            f"{s['dist_to_gp_mean']:.3f} |")
    rows += ["", "| agent | normal average | shifted average | walks again | returns against the protocol record |",
             "|---|---:|---:|---:|---|"]
    for d in diags:
        c, cmp = d["conditions"], d.get("record_check")
        said = ("no record of these agent files" if cmp is None else
                "; ".join(f"{cond} {cmp[cond]['same_return']}/{cmp[cond]['episodes']} the same"
                          for cond in ("normal", "shifted"))
                + f" (record evaluated on {_machine(cmp['machine'])})")
        rows.append(f"| {label(d)} | {c['normal']['average']:.1f} | {c['shifted']['average']:.1f} | "
                    f"{c['shifted']['walks_again']}/{d['episodes']} | {said} |")
    rows += ["", f"Evaluated on {_machine(diags[0]['evaluated']['machine'])}. A guided evaluation depends on the "
             "CPU type and on the BLAS kernels that rebuild the GP when the agent loads: episodes agree with a record "
             "made on the same CPU type and kernels, and may part from one made elsewhere.", ""]
    return "\n".join(rows)


def _machine(m: dict) -> str:
    return ", ".join(str(m[k]) for k in ("cpu_id", "instruction_set", "blas") if m.get(k)) or str(m.get("cpu_model"))


def _variant(d: dict) -> str:
    first, end = d.get("guide_at", (0, None))
    longest = max(e["length"] for c in d["conditions"].values() for e in c["episodes"])
    if (first, end) == (0, None):
        return "guided at every step"
    if first >= longest:
        return "unguided at every step"
    return f"guided at steps {first}-{end - 1}" if end is not None else f"guided from step {first}"


def paired_table(folders: list[Path], command: str, num_resamples: int = 10_000) -> str:
    """Each agent's interventions (`--guide-at`) under the failure against the agent guided at every step and
    unguided at every step, paired over the episodes (the same reset seeds), with 95 % percentile bootstrap
    intervals over them (seed 0)."""
    groups: dict[str, dict[str, dict]] = {}
    for folder in folders:
        for f in sorted(Path(folder).glob("*.json")):
            d = json.loads(f.read_text())
            if d.get("kind") == "gpdp-guidance-diagnostics":
                base = label({**d, "guide_at": [0, None]})
                groups.setdefault(base, {"_order": (base.split(",")[0], d["trained_steps"])})
                groups[base][_variant(d)] = d
    rng = np.random.default_rng(0)

    def diff(a: dict, b: dict) -> str:
        ra = {e["seed"]: e["return"] for e in a["conditions"]["shifted"]["episodes"]}
        rb = {e["seed"]: e["return"] for e in b["conditions"]["shifted"]["episodes"]}
        x = np.array([ra[k] - rb[k] for k in ra if k in rb])
        if not len(x) or not np.any(x):
            return "0"
        lo, hi = np.percentile(rng.choice(x, (num_resamples, len(x))).mean(axis=1), [2.5, 97.5])
        return f"{x.mean():+.0f} [{lo:+.0f}, {hi:+.0f}]"

    rows = ["# Where along the episode the guidance's effect comes from", "",
            f"`{command}` (experiments/guidance_diagnostics.py --paired). Each agent acts guided only at some steps "
            "of each episode and unguided (its own networks, the same noise) at the others; shifted averages, "
            "episodes that walk again, and paired differences over the episodes with 95 % bootstrap intervals.", "",
            "| agent | guidance | shifted average | walks again | minus unguided at every step | "
            "minus guided at every step |", "|---|---|---:|---:|---:|---:|"]
    for base, variants in sorted(groups.items(), key=lambda kv: kv[1].pop("_order")):
        if len(variants) < 2:  # an agent without interventions
            continue
        every, never = variants.get("guided at every step"), variants.get("unguided at every step")
        for name, d in sorted(variants.items(), key=lambda kv: (kv[0] != "guided at every step",
                                                                kv[0] != "unguided at every step", kv[0])):
            c = d["conditions"]["shifted"]
            rows.append(f"| {base} | {name} | {c['average']:.1f} | {c['walks_again']}/{d['episodes']} | "
                        f"{diff(d, never) if never else '—'} | {diff(d, every) if every else '—'} |")
    return "\n".join(rows + [""])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("agents", nargs="*", metavar="AGENT", help="GPDP checkpoint folders with their guidance")
    ap.add_argument("--paired", nargs="+", type=Path, default=None, metavar="DIR",
                    help="instead of evaluating: the --out-dir folders of --guide-at interventions, compared per "
                         "agent and episode with the agent guided and unguided at every step (--out: the table)")
    ap.add_argument("--episodes", type=int, default=10, help="protocol episodes per condition (default: 10)")
    ap.add_argument("--seed", type=int, default=0, help="run seed, as gpdp evaluate --seed (default: 0)")
    ap.add_argument("--guidance-mode", default=None, choices=("eq6", "confidence"),
                    help="default: each agent's own")
    ap.add_argument("--sampler-variance", default=None, choices=("beta", "posterior"),
                    help="default: each agent's own")
    ap.add_argument("--env", default=None, help="task (default: the one the agent was trained on)")
    ap.add_argument("--guide-at", default="0:", metavar="FIRST:END",
                    help="act guided only at the episode steps [FIRST, END), unguided elsewhere (an intervention; "
                         "default 0:, every step). 0:400: through the failure; 400:: after it")
    ap.add_argument("--records", action="append", default=[], type=Path,
                    help="a folder of protocol records (a paper-scale TASK/curve) to compare the returns with")
    ap.add_argument("--out", type=Path, default=None, help="one agent: its JSON")
    ap.add_argument("--out-dir", type=Path, default=None, help="one JSON per agent and table.md")
    a = ap.parse_args(argv)
    command = "python experiments/guidance_diagnostics.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if a.paired is not None:
        text = paired_table(a.paired, command)
        print(text)
        if a.out is not None:
            atomic_write(a.out, lambda f: f.write(text.encode()))
        return 0
    if not a.agents:
        ap.error("name the agents to evaluate, or --paired DIR ... to compare interventions")
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    if a.out is not None and len(a.agents) != 1:
        ap.error("--out takes one agent; use --out-dir for several")
    diags = []
    try:
        guide_at = parse_guide_at(a.guide_at)
        for path in a.agents:
            d = run(path, a.episodes, a.guidance_mode, a.sampler_variance, a.env, a.seed, guide_at)
            checks = [c for c in (compare_with_record(d, r) for r in a.records) if c is not None]
            d["record_check"] = checks[0] if checks else None
            diags.append(d)
            print(f"{label(d)}: normal {d['conditions']['normal']['average']:.1f}, shifted "
                  f"{d['conditions']['shifted']['average']:.1f} ({d['evaluated']['seconds']:.0f} s)", flush=True)
    except GPDPError as exc:
        print(f"guidance_diagnostics: error: {exc}", file=sys.stderr)
        return 2
    text = table(diags, command)
    print(text)
    if a.out is not None:
        atomic_write_json(a.out, diags[0])
    if a.out_dir is not None:
        a.out_dir.mkdir(parents=True, exist_ok=True)
        for d in diags:
            name = re.sub(r"[^a-z0-9]+", "-", label(d).lower()).strip("-")
            atomic_write_json(a.out_dir / f"{name}.json", d)
        atomic_write(a.out_dir / "table.md", lambda f: f.write(text.encode()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
