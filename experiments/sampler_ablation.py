"""Evaluation-time ablation of GPDP's sampler and GP settings on one trained agent (the networks are not retrained).

Every difference between our guided sampler and the authors' code (docs/protocol.md), alone and
combined, under both samplers: last-step guidance, the GP's signal variance (fitted or fixed at 4), the GP's
targets and inputs, per-step clipping, which variance enters eq. 6's weight. Each variant is evaluated with the
protocol (10 episodes per condition, run seed 0) and written to OUT/<variant>.json; existing records are kept,
so an interrupted run resumes. The GP variants are refitted into OUT/guidance/<name>/ (a copy of the agent
with another guidance.npz). Then OUT/ablation.md tabulates every record.

    python experiments/sampler_ablation.py results/walker2d-v5-hours/runs/gpdp-seed0 \
        --dataset results/walker2d-v5-hours/dataset.npz --out results/walker2d-v5-hours/ablation
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from gpdp.agents.gpdp import GPDPPolicy, refit_guidance
from gpdp.checkpoint import atomic_write_bytes, provenance
from gpdp.data import OfflineDataset
from gpdp.evaluation import evaluate
from gpdp.records import read_record, write_record

# GP fits: name -> guidance options (refitted on the trained networks); "as-trained" is the run's own file
# (gp_candidate_variance: the noise of eq. 11's candidates; "as-trained" drew them with beta_i)
GP_FITS = {
    "as-trained": None,
    "sp4": {"gp_signal_variance": "4", "gp_candidate_variance": "beta"},
    "sp4-post": {"gp_signal_variance": "4", "gp_candidate_variance": "posterior"},
    "post": {"gp_signal_variance": "fit", "gp_candidate_variance": "posterior"},
    # what the fit of commit 58ccd13 (2026-12-14) did (sigma_p^2 fitted, candidates with beta_i): "as-trained"
    # for a run whose own guidance file has since been refitted (--as-trained-fit fit-beta)
    "fit-beta": {"gp_signal_variance": "fit", "gp_candidate_variance": "beta"},
    # eq. 9 on raw states, sigma_p fitted, altered targets
    "paper": {"gp_signal_variance": "fit", "gp_standardize": False, "gp_candidate_variance": "beta"},
    "authors": {"gp_signal_variance": "4", "gp_standardize": False, "gp_targets": "dataset",
                "gp_candidate_variance": "beta"},
}

# variant -> (gp fit, sampler options); sampler options not named keep GPDPConfig's field defaults below
BASE = {"guide_last_step": False, "clip_guided_mean": False, "guidance_variance": "step", "sampler_variance": "beta"}


def variants() -> dict[str, tuple[str | None, dict]]:
    v: dict[str, tuple[str | None, dict]] = {}
    for noise in ("beta", "posterior"):
        n = {"sampler_variance": noise}
        v[f"{noise}/unguided"] = (None, n)
        v[f"{noise}/guide-last-step"] = ("as-trained", {**n, "guide_last_step": True})
        v[f"{noise}/guide-last-step+sp4"] = ("sp4", {**n, "guide_last_step": True})
        v[f"{noise}/last-unguided"] = ("as-trained", n)
        v[f"{noise}/last-unguided+sp4"] = ("sp4", n)
        v[f"{noise}/last-unguided+clip"] = ("as-trained", {**n, "clip_guided_mean": True})
        v[f"{noise}/last-unguided+sp4+clip"] = ("sp4", {**n, "clip_guided_mean": True})
        v[f"{noise}/paper-gp"] = ("paper", {**n, "guide_last_step": True})
        v[f"{noise}/paper-gp+last-unguided"] = ("paper", n)
        v[f"{noise}/authors-gp+authors-sampler"] = ("authors", {**n, "clip_guided_mean": True,
                                                                "guidance_variance": "beta"})
        # eq. 11's candidates drawn with the posterior sampler
        v[f"{noise}/last-unguided+post-targets"] = ("post", n)
        v[f"{noise}/last-unguided+sp4+post-targets"] = ("sp4-post", n)
        if noise == "posterior":  # which variance weighs the guidance when the noise is the posterior one
            v[f"{noise}/last-unguided+beta-weight"] = ("as-trained", {**n, "guidance_variance": "beta"})
            v[f"{noise}/last-unguided+sp4+beta-weight"] = ("sp4", {**n, "guidance_variance": "beta"})
    return v


# the rows measured on every training seed: the unguided policies, the old sampler, and the full factorial of
# the three choices that decide the recommended profile (noise x sigma_p^2 fit/4 x candidates' sampler)
CORE = tuple(f"{noise}/{row}" for noise in ("beta", "posterior")
             for row in ("unguided", "guide-last-step", "last-unguided", "last-unguided+sp4",
                         "last-unguided+post-targets", "last-unguided+sp4+post-targets"))


def guidance_dir(run: Path, name: str | None, dataset: OfflineDataset | None, out: Path,
                 as_trained: str | None = None) -> Path:
    if name == "as-trained" and as_trained:
        name = as_trained
    if name in (None, "as-trained"):
        return run
    d = out / "guidance" / name
    if not (d / "guidance.npz").exists():
        if dataset is None:
            raise SystemExit(f"refitting the {name} guidance needs --dataset")
        d.mkdir(parents=True, exist_ok=True)
        for f in ("agent.json", "agent.msgpack", "config.json"):
            if (run / f).exists():
                shutil.copy(run / f, d / f)
        # eq. 11's candidates keyed by 0 for every run and fit, so that rows differ only by their options
        refit_guidance(d, dataset, GP_FITS[name], seed=0)
    return d


def table(out: Path) -> str:
    rows = ["| variant | GP fit | sampler options | normal avg / max | shifted avg / max |",
            "|---|---|---|---:|---:|"]
    for name in variants():
        f = out / (name.replace("/", "__") + ".json")
        if not f.exists():
            continue
        rec = read_record(f)
        c = rec["conditions"]
        opts = ", ".join(f"{k}={v}" for k, v in rec["sampler"].items() if k != "guided")
        cells = " | ".join(f"{c[k]['average']:.1f} / {c[k]['maximum']:.1f}" for k in ("normal", "shifted"))
        gp = rec["gp_fit"] or "-"
        if rec.get("guidance"):
            g = rec["guidance"]
            gp += f" (sp2 {g['signal_variance']:.3g}, l {g['lengthscale']:.3g}, sn2 {g['noise_variance']:.2g})"
        rows.append(f"| {name} | {gp} | {opts} | {cells} |")
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a trained GPDP run folder")
    p.add_argument("--dataset", default=None, help="the dataset it was trained on (for the GP refits)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--only", default=None, help="comma-separated variant names, or 'core' for the main rows")
    p.add_argument("--as-trained-fit", default=None, choices=tuple(k for k in GP_FITS if k != "as-trained"),
                   help="refit this GP in place of the run's own guidance file where a row says as-trained")
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    ds = OfflineDataset.load(a.dataset) if a.dataset else None
    chosen = list(CORE) if a.only == "core" else a.only.split(",") if a.only else list(variants())
    for name in chosen:
        gp, opts = variants()[name]
        f = a.out / (name.replace("/", "__") + ".json")
        if f.exists():
            continue
        t0 = time.perf_counter()
        src = guidance_dir(a.run, gp, ds, a.out, a.as_trained_fit)
        if gp == "as-trained" and a.as_trained_fit:
            gp = a.as_trained_fit
        pol = GPDPPolicy.load(src, guidance=gp is not None, seed=0, **{**BASE, **opts})
        conds = {c: evaluate(pol, "Walker2d-v5", c, a.episodes, seed=0, progress=False) for c in ("normal", "shifted")}
        rec = {"kind": "gpdp-sampler-ablation", "run": str(a.run), "variant": name, "gp_fit": gp,
               "gp_fit_options": GP_FITS.get(gp) if gp else None, "sampler": pol.sampler_settings(),
               "guidance": pol.guidance_summary, "episodes": a.episodes, "seed": 0, **provenance(), "conditions": conds}
        write_record(f, rec)  # the per-step rewards in a traces file beside it (gpdp.records)
        print(f"{name}: normal {conds['normal']['average']:.1f} shifted {conds['shifted']['average']:.1f} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    md = table(a.out)
    atomic_write_bytes(a.out / "ablation.md", (md + "\n").encode())
    print(md)


if __name__ == "__main__":
    main()
