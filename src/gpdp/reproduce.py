"""`gpdp reproduce`: from the shipped SAC agent to the paper's Table 1, figures and statistics.

The `shipped` preset (the default) trains nothing: it evaluates the GPDP, Diffusion-QL and SAC agents shipped
with the package (`gpdp info gpdp:Walker2d-v5` says where they came from) with the same protocol, writes the
same report and a GIF of GPDP under the failure. The training presets run these steps:

Steps, each skipped when its output exists (so an interrupted reproduce resumes; `--force` redoes all):
  1. dataset: the medium-expert recipe from the shipped agent;
  2. for every seed: train GPDP (+ fit guidance) and Diffusion-QL, resuming partial runs;
  3. evaluate SAC-S, SAC-D (once: one behaviour agent), and per seed GPDP, Diffusion (no guidance) and
     D-QL, under the normal and the shifted condition, with the protocol's episode seeds;
  4. results.json (every episode), table.md (Table 1 layout with the paper's numbers), figures.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from gpdp.checkpoint import atomic_write_bytes, atomic_write_json, output_folder, provenance
from gpdp.errors import GPDPError
from gpdp.records import same_record, write_record
from gpdp.rows import POLICY_ROWS


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    dataset_size: int
    gpdp_steps: int
    dql_steps: int
    seeds: tuple[int, ...]
    episodes: int = 10
    gp_points: int = 1000
    hidden: tuple[int, ...] = (256, 256, 256)
    shipped: bool = False  # evaluate the agents shipped with the package instead of training
    gif_steps: int = 0  # render the first this many steps of GPDP's first shifted episode (0: no GIF)


PRESETS = {
    "shipped": Preset("shipped", "the trained agents shipped with the package, evaluated under both conditions "
                      "(about a minute on 2 CPU cores; trains nothing: the training presets do)",
                      dataset_size=0, gpdp_steps=0, dql_steps=0, seeds=(0,), shipped=True, gif_steps=520),
    "quick": Preset("quick", "smoke-scale demonstration (about 10 minutes on 2 CPU cores); its numbers say the "
                    "pipeline works, not how the algorithms compare", dataset_size=100_000, gpdp_steps=10_000,
                    dql_steps=2_000, seeds=(0, 1)),
    "hours": Preset("hours", "the full 1e6 dataset, 300k GPDP and 150k D-QL updates per training seed (about 1 h "
                    "GPDP + 45 min D-QL per seed on 2 CPU cores; D-QL's update is 2.4x slower); seed 0 unless "
                    "--seeds", dataset_size=1_000_000, gpdp_steps=300_000,
                    dql_steps=150_000, seeds=(0,)),
    "paper": Preset("paper", "the paper's protocol: 1e6 transitions, 2e6 gradient steps per agent",
                    dataset_size=1_000_000, gpdp_steps=2_000_000, dql_steps=2_000_000, seeds=(0,)),
}


def reproduce(preset: Preset, out: Path, env_id: str = "Walker2d-v5", behaviour: str | None = None,
              force: bool = False, progress: bool | None = None, log=print, profile: str = "recommended",
              evaluate_only: bool = False, curves: bool = True, dql_select_on_test: bool = False,
              episode_seeds: str | None = None, replan: bool = False) -> dict:
    """`evaluate_only`: train nothing; evaluate and report the runs that have finished training to the preset's
    updates (the seeds still training elsewhere, e.g. by a campaign script, are left out of the table and named
    in the log). `replan` (with `evaluate_only`; for a sweep, which owns the folder and trains its runs): a
    plan.json of another scale is replaced instead of refused, so the table follows the sweep file's scale.
    `episode_seeds`: the test episodes' reset rule (`protocol` or `authors`), instead of the profile's.
    `dql_select_on_test`: add the column "D-QL (selected on test)", per training seed the snapshot (or final
    agent) with the best normal average on the test episodes themselves, as the authors' code selects its
    D-QL checkpoint; it is labelled as such and takes no part in the claims."""
    from gpdp.agents.diffusion_ql import DQLConfig, DQLPolicy, train_dql
    from gpdp.agents.gpdp import GPDPConfig, GPDPPolicy, train_gpdp
    from gpdp.agents.sac import SACPolicy
    from gpdp.collect import collect_dataset, load_behaviour_policy
    from gpdp.data import OfflineDataset
    from gpdp.policies import resolve_sac_path
    from gpdp.profiles import DATASET_SETTINGS, behaviour_options, config_for, evaluation_options, sampler_options

    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise GPDPError("reproduce draws figures with matplotlib: pip install 'gpdp[plots]'") from None
    out = output_folder(out, create=False)
    if preset.shipped and behaviour is not None:
        raise GPDPError("the shipped preset evaluates the shipped agents; --behaviour is for the training presets")
    if preset.shipped and dql_select_on_test:
        raise GPDPError("--dql-select-on-test picks among a training run's snapshots; the shipped preset has none")
    from gpdp.evaluation import episode_seed

    if episode_seeds is not None:
        episode_seed(0, 0, episode_seeds)  # an unknown rule fails here, before anything is written
    episode_seeds = evaluation_options(profile, {"episode_seeds": episode_seeds})["episode_seeds"]
    if preset.shipped:
        _shipped_dirs(env_id)  # fail before touching --out when there is nothing to evaluate
    if force and out.exists():
        shutil.rmtree(out)
    output_folder(out)
    t_start = time.perf_counter()
    if preset.shipped:
        return reproduce_shipped(preset, out, env_id, t_start, progress, log, profile, episode_seeds)
    behaviour = behaviour or env_id
    sac_dir = resolve_sac_path(behaviour)
    plan_file = out / "plan.json"
    plan = {"preset": asdict(preset), "env_id": env_id, "behaviour": str(behaviour), "profile": profile,
            "episode_seeds": episode_seeds}
    if plan_file.exists():
        old = json.loads(plan_file.read_text())
        # more (or other) seeds add run folders beside the old ones: only the scale and the profile must agree;
        # a plan written before profiles existed trained what the recommended profile trains
        # preset fields added since the plan was written take their values from this preset (the old code had
        # no such setting, which is what the field's default means)
        # the description is text, not a setting: a reworded preset still matches its old plans
        old_preset = {**plan["preset"], **old["preset"], "seeds": None, "description": plan["preset"]["description"]}
        # a plan written before --episode-seeds existed evaluated with its profile's rule
        same = {**old, "profile": old.get("profile", "recommended"), "preset": old_preset,
                "episode_seeds": _plan_episode_seeds(old)}
        new = json.loads(json.dumps({**plan, "preset": {**plan["preset"], "seeds": None}}))
        if same != new and not (replan and evaluate_only):
            raise GPDPError(f"{out} holds a reproduce run with another plan ({old['preset']['name']}); "
                            "use another --out or --force")
        if same != new:  # the sweep's table at its file's scale: only the runs trained to it are reported
            log(f"[0/4] {plan_file} described another scale: the table is written for this one, from the runs "
                "trained to it")
            atomic_write_json(plan_file, plan)
    else:
        atomic_write_json(plan_file, plan)

    # 1. dataset
    ds_path = out / "dataset.npz"
    if not ds_path.exists():
        reset_seeds = behaviour_options(profile, keys=DATASET_SETTINGS)["reset_seeds"]
        log(f"[1/4] collecting the dataset ({preset.dataset_size} transitions, {reset_seeds} reset seeds) from "
            f"{sac_dir}")
        ds = collect_dataset(load_behaviour_policy(str(sac_dir)), preset.dataset_size, seed=0, env_id=env_id,
                             progress=progress, reset_seeds=reset_seeds)
        ds.save(ds_path)
    else:
        log(f"[1/4] reusing {ds_path}")
    ds = OfflineDataset.load(ds_path)

    # 2. training
    runs = out / "runs"
    gcfg = config_for(GPDPConfig, profile, gp_points=preset.gp_points, hidden=tuple(preset.hidden))
    dcfg = config_for(DQLConfig, profile, hidden=tuple(preset.hidden))
    finished: dict[str, list[int]] = {"gpdp": [], "dql": []}
    for seed in preset.seeds:
        for name, steps, train, cfg in (("gpdp", preset.gpdp_steps, train_gpdp, gcfg),
                                        ("dql", preset.dql_steps, train_dql, dcfg)):
            d = runs / f"{name}-seed{seed}"
            trained = _trained_steps(d)
            if trained == steps:
                log(f"[2/4] reusing {d}")
                finished[name].append(seed)
                continue
            if evaluate_only:
                log(f"[2/4] {d} has not finished training to {steps} updates"
                    + ("" if trained is None else f" (its agent has {trained})") + ": left out (--evaluate-only)")
                continue
            if trained is not None and trained > steps:
                raise GPDPError(f"{d} holds an agent trained for {trained} updates, more than this preset's "
                                f"{steps}; use another --out or --force")
            log(f"[2/4] training {name} seed {seed} for {steps} updates -> {d}")
            res = train(cfg, ds, d, steps=steps, seed=seed, resume=(d / "loop.json").exists(), progress=progress,
                        updates_per_dispatch=min(500 if name == "gpdp" else 100, steps),
                        checkpoint_every=min(50_000, steps), log_every=min(5_000, steps), dataset_path=str(ds_path),
                        snapshot_every=50_000 if steps >= 100_000 else None, profile=profile)
            if not res.get("done"):
                raise KeyboardInterrupt
            finished[name].append(seed)

    # 3. evaluation
    evals = out / "evals"
    evals.mkdir(exist_ok=True)
    # (training seed, maker, the folder it loads, its sampler settings) per policy: the folder's files and the
    # settings key the cached evaluation
    policies = {"SAC-S": [(None, lambda s: SACPolicy.load(sac_dir, deterministic=False, seed=s), sac_dir, {})],
                "SAC-D": [(None, lambda s: SACPolicy.load(sac_dir, deterministic=True, seed=s), sac_dir, {})]}
    # the profile's sampling settings apply to every diffusion policy, as `gpdp evaluate --profile` does
    gpdp_sampling = sampler_options(profile, GPDPConfig)
    dql_sampling = sampler_options(profile, DQLConfig)
    for seed in finished["gpdp"]:
        g = runs / f"gpdp-seed{seed}"
        policies.setdefault("GPDP", []).append(
            (seed, lambda s, g=g: GPDPPolicy.load(g, seed=s, **gpdp_sampling), g, gpdp_sampling))
        policies.setdefault("Diffusion (no guidance)", []).append(
            (seed, lambda s, g=g: GPDPPolicy.load(g, guidance=False, seed=s, **gpdp_sampling), g, gpdp_sampling))
    for seed in finished["dql"]:
        q = runs / f"dql-seed{seed}"
        policies.setdefault("D-QL", []).append(
            (seed, lambda s, q=q: DQLPolicy.load(q, seed=s, **dql_sampling), q, dql_sampling))
    records: dict[str, list[dict]] = {}
    for algo, items in policies.items():
        for seed, make, source, settings in items:
            tag = algo.split(" ")[0].lower() + ("" if seed is None else f"-seed{seed}")
            f = evals / f"{tag}.json"
            rec = evaluation_cached(f, algo, seed, make, env_id, preset.episodes, episode_seeds, progress, log,
                                    f"[3/4] evaluating {algo}" + ("" if seed is None else f" (training seed {seed})"),
                                    source=source, settings=settings)
            records.setdefault(algo, []).append(rec)

    # 3b. learning curves from the runs' snapshots (every 50k updates), each evaluated with the protocol
    points = learning_curves(runs, ds, env_id, preset.episodes, episode_seeds, evals / "curves", progress,
                             log, gpdp_sampling, dql_sampling) if curves else []

    notes = []
    if dql_select_on_test:
        from gpdp.report import DQL_SELECTED

        chosen = select_on_test(records.get("D-QL", []), points, runs, env_id, preset.episodes, episode_seeds,
                                evals, progress, log, dql_sampling)
        if chosen:
            records[DQL_SELECTED] = chosen
            notes.append(f"{DQL_SELECTED}: per training seed the snapshot with the best normal average on these "
                         "same test episodes (" + ", ".join(f"seed {r['training_seed']}: {r['updates']} updates"
                                                           for r in chosen) +
                         "), the authors' model selection; selection on the test set, so not a fair baseline and "
                         "not one of the claims' baselines")

    # a profile's training settings act only on agents trained with it: name any the agents here lack
    for name, cls in (("gpdp", GPDPConfig), ("dql", DQLConfig)):
        for seed in finished[name]:
            trained = cls.from_dict(json.loads((runs / f"{name}-seed{seed}" / "agent.json").read_text())["config"])
            wanted = config_for(cls, profile)
            if trained.beta_min != wanted.beta_min:
                notes.append(f"{name} seed {seed} was trained with beta_min {trained.beta_min}, not the profile's "
                             f"{wanted.beta_min}: only the profile's guidance, sampling and evaluation settings apply")

    # 4. report
    log("[4/4] writing the table, statistics and figures")
    summary = write_report(records, out, preset, env_id, time.perf_counter() - t_start, profile, points, notes,
                           episode_seeds=episode_seeds, behaviour=behaviour_recipe(sac_dir))
    return summary


def select_on_test(final: list[dict], points: list[dict], runs: Path, env_id: str, episodes: int,
                   episode_seeds: str, evals: Path, progress, log, sampling: dict) -> list[dict]:
    """Per D-QL training seed, the full record of the snapshot (or final agent) with the highest normal average
    on the test episodes: the authors' selection of their D-QL checkpoint (evaluated every 10 epochs on the
    same seeds, the best kept)."""
    from gpdp.agents.base import snapshot_dir
    from gpdp.agents.diffusion_ql import DQLPolicy
    from gpdp.checkpoint import read_json

    out = []
    for rec in final:
        seed = rec["training_seed"]
        run = runs / f"dql-seed{seed}"
        trained = read_json(run / "agent.json", "D-QL checkpoint").get("trained_steps")
        best = (rec["conditions"]["normal"]["average"], trained, None)
        for p in points:
            if p["algorithm"] == "D-QL" and p["run"] == run.name and p["updates"] != trained:
                best = max(best, (p["conditions"]["normal"]["average"], p["updates"], p["updates"]),
                           key=lambda b: b[0])
        _, updates, snap = best
        if snap is None:
            chosen = dict(rec)
        else:
            d = snapshot_dir(run, snap)
            chosen = evaluation_cached(evals / f"dql-selected-seed{seed}-step-{snap}.json", "D-QL", seed,
                                       lambda s, d=d: DQLPolicy.load(d, seed=s, **sampling), env_id, episodes,
                                       episode_seeds, progress, log,
                                       f"[3/4] evaluating D-QL seed {seed} at {snap} updates (selected on test)",
                                       source=d, settings=sampling)
        out.append({**chosen, "algorithm": "D-QL (selected on test)", "updates": updates})
    return out


# the files an evaluated agent is loaded from (GPDP / D-QL run or snapshot folders; SAC runs): their digests key a
# cached evaluation, so an agent trained further, refitted or replaced after its evaluation is evaluated again
AGENT_FILES = ("agent.json", "agent.msgpack", "guidance.npz", "policy.json", "policy.msgpack")


def evaluation_key(source: Path | None, algo: str, env_id: str, episodes: int, episode_seeds: str,
                   settings: dict | None = None) -> dict:
    """What a cached evaluation record depends on: the policy, the task, the episodes, the sampler settings,
    the SHA-256 of each agent file in `source`, and the row rule of gpdp.rows (a record made before it, when an
    episode depended on the number of episodes beside it, is evaluated again)."""
    import hashlib

    files = {}
    for name in AGENT_FILES if source is not None else ():
        f = Path(source) / name
        if f.is_file():
            files[name] = hashlib.sha256(f.read_bytes()).hexdigest()
    return json.loads(json.dumps({"algorithm": algo, "env_id": env_id, "episodes": episodes,
                                  "episode_seeds": episode_seeds, "settings": settings or {}, "agent_files": files,
                                  "policy_rows": POLICY_ROWS}))


def cached_record(f: Path, key: dict, log) -> dict | None:
    """The record in `f` if it was evaluated under `key`, else None (saying why when there was a record)."""
    from gpdp.checkpoint import read_json

    if not f.exists():
        return None
    rec = read_json(f, "evaluation record")
    if rec.get("evaluated_on") == key:
        return rec
    log(f"{f} was evaluated on another agent or with other settings: evaluating again")
    return None


def _trained_steps(run: Path) -> int | None:
    """The updates of a run folder's final agent (agent.json), or None while it has none."""
    from gpdp.checkpoint import read_json

    if not (run / "agent.json").exists():
        return None
    meta = read_json(run / "agent.json", "agent record")
    return int(meta.get("trained_steps") or meta.get("config", {}).get("steps") or 0)


def evaluation_cached(f: Path, algo: str, seed: int | None, make, env_id: str, episodes: int, episode_seeds: str,
                      progress: bool | None, log, message: str, source: Path | None = None,
                      settings: dict | None = None) -> dict:
    """The record of `make(0)` evaluated under both conditions with the protocol, read from `f` if it is there and
    was evaluated on the same agent files in `source` with the same settings (`evaluation_key`)."""
    from gpdp.evaluation import evaluate

    key = evaluation_key(source, algo, env_id, episodes, episode_seeds, settings)
    rec = cached_record(f, key, log)
    if rec is not None:
        return rec
    log(message)
    pol = make(0)
    rec = {"algorithm": algo, "training_seed": seed,
           "sampler": pol.sampler_settings() if hasattr(pol, "sampler_settings") else None,
           "conditions": {c: evaluate(pol, env_id, c, episodes, seed=0, progress=progress,
                                      episode_seeds=episode_seeds) for c in ("normal", "shifted")},
           "evaluated_on": key}
    atomic_write_json(f, rec)
    return rec


def _plan_episode_seeds(plan: dict) -> str:
    """The episode-seed rule of a plan.json; a plan written before --episode-seeds existed used its profile's."""
    from gpdp.profiles import evaluation_options

    return plan.get("episode_seeds") or evaluation_options(plan.get("profile", "recommended"))["episode_seeds"]


def _shipped_dirs(env_id: str) -> dict[str, Path]:
    from gpdp.policies import shipped_agent_dir, shipped_env_ids

    dirs = {kind: shipped_agent_dir(env_id, kind) for kind in ("sac-d", "gpdp", "dql")}
    missing = [k for k, d in dirs.items() if d is None]
    if missing:
        have = ", ".join(shipped_env_ids("gpdp")) or "none"
        raise GPDPError(f"no {' / '.join(missing)} agent is shipped for {env_id} (the shipped preset exists for: "
                        f"{have}); train one with --preset quick|hours|paper")
    return dirs


def reproduce_shipped(preset: Preset, out: Path, env_id: str, t_start: float, progress: bool | None, log,
                      profile: str, episode_seeds: str) -> dict:
    """Evaluate the shipped agents with the protocol and write the report (the `shipped` preset)."""
    from gpdp.agents.diffusion_ql import DQLConfig, DQLPolicy
    from gpdp.agents.gpdp import GPDPConfig, GPDPPolicy
    from gpdp.agents.sac import SACPolicy
    from gpdp.checkpoint import read_json
    from gpdp.profiles import sampler_options

    dirs = _shipped_dirs(env_id)
    plan_file = out / "plan.json"
    plan = {"preset": asdict(preset), "env_id": env_id, "profile": profile, "episode_seeds": episode_seeds,
            "agents": {k: read_json(d / "shipped.json", "shipped-agent record")["params_hash"]
                       for k, d in dirs.items() if k != "sac-d"}}
    old = read_json(plan_file, "plan") if plan_file.exists() else None
    if old is not None:
        old["episode_seeds"] = _plan_episode_seeds(old)
    if old is not None and old != json.loads(json.dumps(plan)):
        raise GPDPError(f"{out} holds a reproduce run with another plan (preset, profile or shipped agents); "
                        "use another --out or --force")
    atomic_write_json(plan_file, plan)
    shipped = {k: read_json(d / "shipped.json", "shipped-agent record") for k, d in dirs.items() if k != "sac-d"}
    gpdp_sampling = sampler_options(profile, GPDPConfig)
    dql_sampling = sampler_options(profile, DQLConfig)
    g, q, sac = dirs["gpdp"], dirs["dql"], dirs["sac-d"]
    g_seed, q_seed = shipped["gpdp"]["training_seed"], shipped["dql"]["training_seed"]
    policies = {"SAC-S": (None, lambda s: SACPolicy.load(sac, deterministic=False, seed=s), sac, {}),
                "SAC-D": (None, lambda s: SACPolicy.load(sac, deterministic=True, seed=s), sac, {}),
                "GPDP": (g_seed, lambda s: GPDPPolicy.load(g, seed=s, **gpdp_sampling), g, gpdp_sampling),
                "Diffusion (no guidance)": (g_seed, lambda s: GPDPPolicy.load(g, guidance=False, seed=s,
                                                                              **gpdp_sampling), g, gpdp_sampling),
                "D-QL": (q_seed, lambda s: DQLPolicy.load(q, seed=s, **dql_sampling), q, dql_sampling)}
    evals = out / "evals"
    evals.mkdir(exist_ok=True)
    records: dict[str, list[dict]] = {}
    for i, (algo, (seed, make, source, settings)) in enumerate(policies.items(), 1):
        f = evals / f"{algo.split(' ')[0].lower()}.json"
        records[algo] = [evaluation_cached(f, algo, seed, make, env_id, preset.episodes, episode_seeds, progress,
                                           log, f"[{i}/{len(policies)}] evaluating the shipped {algo} under both "
                                           "conditions", source=source, settings=settings)]

    notes = []
    if profile != shipped["gpdp"].get("guidance_profile", "recommended"):
        notes.append(f"the shipped GPDP guidance was fitted with the recommended profile; only the `{profile}` "
                     "profile's sampling and evaluation settings apply here (refit a copy with "
                     "`gpdp train gpdp --refit-guidance --profile ...` for its GP settings)")
    gif = out / "gpdp-shifted.gif"
    if preset.gif_steps and not gif.exists():
        from gpdp.render import render_episode

        log(f"rendering GPDP's first shifted episode ({preset.gif_steps} steps) -> {gif}")
        try:
            render_episode(GPDPPolicy.load(g, seed=0, **gpdp_sampling), env_id, "shifted", 0, gif,
                           max_steps=preset.gif_steps, every=4, width=256, height=192, progress=progress,
                           episode_seeds=episode_seeds)
        except GPDPError as exc:  # no GL back-end or no video extra: the table does not depend on the GIF
            notes.append(f"no GIF: {exc}")
            log(f"warning: no GIF ({exc})")

    def origin(rec: dict, label: str) -> str:
        seeds = rec.get("all_training_seeds") or {}
        spread = ""
        if seeds:
            spread = (f"; that run's training seeds {seeds['seeds']} average {seeds['averages']['normal']} normal "
                      f"and {seeds['averages']['shifted']} shifted")
        return (f"{label} `{rec['name']}` is training seed {rec['training_seed']} of `{rec['source_run']}` "
                f"({rec['updates']} updates on the dataset {rec['dataset_hash'][:8]}... of `{rec['dataset_recipe']}`, "
                f"trained by {rec['trained_by']}{spread})")

    multi = (shipped["gpdp"].get("all_training_seeds") or {}).get("results")
    scale = ("the agents shipped with the package, not trained here: " + "; ".join(
        [origin(shipped["gpdp"], "GPDP (and Diffusion: its networks without guidance)"),
         origin(shipped["dql"], "D-QL"), "SAC-S / SAC-D are the shipped behaviour agent"]) +
        f". {preset.episodes} evaluation episodes per condition, profile `{profile}`. One training seed per "
        "algorithm, so the intervals below are over evaluation episodes, not training seeds" + (
            f"; the multi-seed comparison is in {Path(multi).parent / 'table.md'}" if multi else ""))
    log("writing the table and figures")
    return write_report(records, out, preset, env_id, time.perf_counter() - t_start, profile, None, notes,
                        scale=scale, gif=gif.exists(), episode_seeds=episode_seeds, behaviour=behaviour_recipe(sac))


def learning_curves(runs: Path, dataset, env_id: str, episodes: int, episode_seeds: str, cache: Path,
                    progress: bool | None, log=print, gpdp_sampling: dict | None = None,
                    dql_sampling: dict | None = None) -> list[dict]:
    """Evaluate every `runs/*/snapshots/step-N/`: GPDP guided (its guidance refitted on that snapshot with the
    run's own settings) and unguided, D-QL as it acts, each with the profile's sampling settings (as the final
    agents). One record per (run, step, policy), cached in `cache`."""
    cache.mkdir(parents=True, exist_ok=True)
    points: list[dict] = []
    for run in sorted(runs.glob("*-seed*")):
        kind, _, seed = run.name.rpartition("-seed")
        if kind not in ("gpdp", "dql") or not seed.isdigit():
            continue  # another profile's run kept beside these (e.g. gpdp-authors-seed0): not this table's
        for snap in sorted((run / "snapshots").glob("step-*")):
            step = int(snap.name[5:])
            settings = (dql_sampling if kind == "dql" else gpdp_sampling) or {}
            for algo in SNAPSHOT_POLICIES[kind]:
                f = cache / f"{run.name}-{algo.split(' ')[0].lower()}-{snap.name}.json"
                key = evaluation_key(snap, algo, env_id, episodes, episode_seeds, settings)
                rec = cached_record(f, key, log)
                if rec is not None:
                    points.append(rec)
                    continue
                ev = evaluate_snapshot(snap, algo, dataset, env_id, episodes, episode_seeds, settings, progress,
                                       log, f"{algo} of {run.name} at {step} updates", prefix="[3/4] ")
                rec = {"algorithm": algo, "run": run.name, "training_seed": int(seed), "updates": step,
                       "conditions": {c: {k: v for k, v in cond.items() if k != "episodes"}
                                      for c, cond in ev["conditions"].items()},
                       "evaluated_on": ev["evaluated_on"]}
                atomic_write_json(f, rec)
                points.append(rec)
    return points


# the policies a run's snapshot is evaluated as, per kind of run, in this order (GPDP first: its guidance is
# refitted into the snapshot before the unguided networks' evaluation key is taken)
SNAPSHOT_POLICIES = {"gpdp": ("GPDP", "Diffusion (no guidance)"), "dql": ("D-QL",)}


def snapshot_policy(folder: Path, algo: str, sampling: dict | None = None):
    """A snapshot's (or a run's) policy as the learning curves evaluate it: seed 0 and the profile's sampling
    settings; "GPDP" guided by the folder's guidance, "Diffusion (no guidance)" its networks alone, "D-QL" as
    it acts."""
    from gpdp.agents.diffusion_ql import DQLPolicy
    from gpdp.agents.gpdp import GPDPPolicy

    if algo == "D-QL":
        return DQLPolicy.load(folder, seed=0, **(sampling or {}))
    if algo not in SNAPSHOT_POLICIES["gpdp"]:
        raise GPDPError(f"no snapshot policy {algo!r}; choose one of GPDP, Diffusion (no guidance), D-QL")
    return GPDPPolicy.load(folder, guidance=algo == "GPDP", seed=0, **(sampling or {}))


def fit_snapshot_guidance(snap: Path, dataset, log=print, prefix: str = "") -> bool:
    """Fit GPDP's guidance into a snapshot folder that has none, as at the end of training (`refit_guidance` with
    the run's own settings and seed); whether it fitted one."""
    from gpdp.agents.gpdp import refit_guidance

    if (Path(snap) / "guidance.npz").exists():
        return False
    log(f"{prefix}fitting the guidance of {snap}")
    refit_guidance(snap, dataset, {})  # the run's own seed, as at the end of training
    return True


def evaluate_snapshot(snap: Path, algo: str, dataset, env_id: str, episodes: int, episode_seeds: str,
                      settings: dict | None, progress: bool | None, log=print, what: str | None = None,
                      prefix: str = "") -> dict:
    """One policy of a snapshot (or run) folder evaluated under both conditions with the protocol, as the learning
    curves do: GPDP's guidance is first fitted into the folder when it has none (`refit_guidance` with the run's
    own settings and seed, as at the end of training; `dataset`: the run's OfflineDataset, only read then).
    Returns `evaluated_on` (`evaluation_key`, taken after the fit), `sampler` and the full condition records,
    every episode's rewards included."""
    from gpdp.evaluation import evaluate

    snap = Path(snap)
    if algo == "GPDP":
        fit_snapshot_guidance(snap, dataset, log, prefix)
    key = evaluation_key(snap, algo, env_id, episodes, episode_seeds, settings)  # with its guidance
    log(f"{prefix}evaluating {what or f'{algo} of {snap}'}")
    pol = snapshot_policy(snap, algo, settings)
    return {"evaluated_on": key,
            "sampler": pol.sampler_settings() if hasattr(pol, "sampler_settings") else None,
            "conditions": {c: evaluate(pol, env_id, c, episodes, seed=0, progress=progress,
                                       episode_seeds=episode_seeds) for c in ("normal", "shifted")}}


def behaviour_recipe(sac_dir: Path) -> str:
    """The SAC recipe of a behaviour agent's folder, in words (`gpdp.profiles.sac_recipe`)."""
    from gpdp.profiles import sac_recipe

    for name, key in (("policy.json", "config"), ("config.json", None)):
        f = Path(sac_dir) / name
        if f.exists():
            try:
                d = json.loads(f.read_text())
            except ValueError:
                continue
            return sac_recipe(d.get(key, {}) if key else d)
    return "SAC recipe unknown (the agent's folder saves no config)"


def write_report(records: dict[str, list[dict]], out: Path, preset: Preset, env_id: str, elapsed: float,
                 profile: str = "recommended", curves: list[dict] | None = None,
                 notes: list[str] | None = None, scale: str | None = None, gif: bool = False,
                 episode_seeds: str = "protocol", evaluated: dict | None = None,
                 behaviour: str | None = None) -> dict:
    """table.md, results.json and the figures of these evaluation records. `evaluated`: the stored report the
    records come from, when only the statistics are computed again (experiments/intervals.py --rewrite): the
    machine, versions and commit stay the evaluations' own, and the table says where its statistics were made."""
    from gpdp.report import (
        aggregate,
        claims,
        plot_return_distributions,
        plot_shifted_rewards,
        poi_markdown,
        recovery_markdown,
        table1_markdown,
    )

    agg = {a: {c: aggregate([r["conditions"][c] for r in recs]) for c in ("normal", "shifted")}
           for a, recs in records.items()}
    one_run = all(len(recs) == 1 for a, recs in records.items())
    if one_run:  # one training run per algorithm: P(X > Y) over evaluation episodes, labelled as such
        poi_title = "Probability of improvement (one training run per algorithm, so over evaluation episodes):"
        cells = ("Cells: ours [95 % percentile bootstrap interval of the average over the evaluation episodes] "
                 "(paper). One training run per algorithm: the interval says how sure the average of this run is, "
                 "not how another training seed would do.")
    else:
        poi_title = "Probability of improvement:"
        cells = ("Cells: ours [95 % Student t interval over training seeds] (paper). Average = mean over training "
                 "seeds of the per-seed average; maximum = mean over seeds of the per-seed maximum. The SAC rows are "
                 "one behaviour agent, so their interval is a percentile bootstrap over evaluation episodes.")
    checked = claims(agg)
    prov = provenance()
    when = f"wall time {elapsed / 60:.1f} min (this call; reused steps not counted)"
    if evaluated is not None:
        now = prov
        prov = {k: evaluated.get(k) for k in ("created", "git_commit", "versions", "machine", "bf16_matmul",
                                               "packages")}
        prov["statistics_recomputed"] = {"git_commit": now["git_commit"], "created": now["created"]}
        when = (f"evaluated {prov['created']}; the intervals and probabilities recomputed from its episode records "
                f"at commit {(now['git_commit'] or '?')[:7]} (`python experiments/intervals.py --rewrite`)")
    m, v = prov.get("machine") or {}, prov.get("versions") or {}
    cpu = m.get("cpu_model") or f"{m.get('processor', '?')} (the record names no CPU model)"
    isa = f" ({m['instruction_set']})" if m.get("instruction_set") else ""
    scale = scale or (f"preset `{preset.name}`: {preset.dataset_size} transitions, GPDP {preset.gpdp_steps} and D-QL "
             f"{preset.dql_steps} updates, training seeds {', '.join(map(str, preset.seeds))}, "
             f"{preset.episodes} evaluation episodes per condition, profile `{profile}`")
    clauses = []
    if behaviour:
        clauses.append(f"; the behaviour agent (SAC-S / SAC-D and the dataset's source): {behaviour}")
    if episode_seeds != "protocol":
        clauses.append(f", episode seeds `{episode_seeds}` (every test episode resets with seed 2203, as in the "
                       "authors' code)")
    # a scale line kept from an older table (experiments/intervals.py --rewrite) already has its clauses
    scale += "".join(c for c in clauses if c not in scale)
    for c in clauses:  # and a table rewritten before this rule could have one twice
        while scale.count(c) > 1:
            i = scale.rfind(c)
            scale = scale[:i] + scale[i + len(c):]
    paper = env_id.split("-")[0] == "Walker2d"  # the paper's Table 1 is Walker2d's only
    if not paper:
        cells = cells.replace(" (paper)", "")
    md = [f"# {env_id.split('-')[0]} reproduction ({preset.name})", "",
          f"{preset.description}.", "", f"Scale: {scale}.", "",
          f"Machine: {m.get('cpus', '?')} CPUs, {cpu}{isa}; MuJoCo {v.get('mujoco')}, JAX {v.get('jax')}; "
          f"commit {prov['git_commit']}; {when}.", "",
          *[f"Note: {n}." for n in (notes or [])], *([""] if notes else []),
          cells, "", table1_markdown(agg, with_paper=paper), "", poi_title, "",
          poi_markdown(records), "", "Claims of the paper at this scale:", ""]
    for c in checked:
        md.append(f"- {'HOLDS' if c['holds'] else 'DOES NOT HOLD'}: {c['claim']} ({c['detail']})")
    md += ["", "Recovery under the shift (return per phase of the shifted episodes, all seeds and episodes; "
           "'walking again': at least half the pre-failure reward rate after the failure):", "",
           recovery_markdown(records), ""]
    if curves:
        from gpdp.report import curves_markdown, plot_curves

        plot_curves(curves, out / "fig_curves.png")
        md += ["Return vs updates (`fig_curves.png`, `curves` in results.json): protocol evaluations of the "
               "snapshots kept every 50k updates; average return per training seed, normal / shifted:", "",
               curves_markdown(curves), ""]
    if gif:
        md += ["`gpdp-shifted.gif`: GPDP's first shifted episode (the protocol's episode 0), the failure window "
               "marked in red.", ""]
    result = {"kind": "gpdp-reproduce", "preset": asdict(preset), "profile": profile, "env_id": env_id,
              "episode_seeds": episode_seeds, "behaviour_recipe": behaviour, **prov,
              "aggregate": agg, "claims": checked, "records": records, "curves": curves or []}
    if _same_results(out, result):  # the same evaluations and statistics: keep the committed files as they are
        print((out / "table.md").read_text())
        return {"table": str(out / "table.md"), "results": str(out / "results.json"), "claims": checked,
                "unchanged": True}
    atomic_write_bytes(out / "table.md", "\n".join(md).encode())
    write_record(out / "results.json", result)  # the per-step rewards in a traces file beside it (gpdp.records)
    first = {a: recs[0]["conditions"]["shifted"] for a, recs in records.items()}
    plot_shifted_rewards(first, out / "fig_shifted_rewards.png")
    per_algo = {a: {c: [e["return"] for r in recs for e in r["conditions"][c]["episodes"]]
                    for c in ("normal", "shifted")} for a, recs in records.items()}
    plot_return_distributions(per_algo, out / "fig_returns.png")
    print("\n".join(md))
    return {"table": str(out / "table.md"), "results": str(out / "results.json"), "claims": checked}


RESULT_KEYS = ("kind", "preset", "profile", "env_id", "episode_seeds", "aggregate", "claims", "records", "curves")


def _same_results(out: Path, result: dict) -> bool:
    """Whether out/results.json already holds these results (everything but when, where and by which commit they
    were written; the rewards compared as stored, in float32): a table step called again over unchanged
    evaluations then rewrites nothing, whether the committed record is compact or in the older one-file form."""
    if not (out / "table.md").exists():
        return False
    return same_record(out / "results.json", result, RESULT_KEYS)


def preset_from_args(name: str, seeds: tuple[int, ...] | None) -> Preset:
    if name not in PRESETS:
        raise GPDPError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    p = PRESETS[name]
    if p.shipped and seeds:
        raise GPDPError("the shipped preset evaluates the one shipped agent per algorithm; --seeds is for the "
                        "training presets")
    return replace(p, seeds=tuple(seeds)) if seeds else p
