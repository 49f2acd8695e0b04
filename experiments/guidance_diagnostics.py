"""How much does GPDP's GP guidance act along real trajectories? For the protocol's first episodes of each
condition, run the guided policy and record, at every step, the GP posterior variance at the state relative
to its prior sigma_p^2 (0: on the data, 1: far from it), the guidance weight beta_i / max(var, beta_i) of the
last reverse step, and how far the guided action is from the GP mean and from an unguided sample.
Summaries per phase (before, during and after the actuator failure of the shifted condition).

    python experiments/guidance_diagnostics.py results/walker2d-v5-hours/runs/gpdp-seed0 --episodes 3 \
        --out results/walker2d-v5-hours/guidance_diagnostics.json
"""

from __future__ import annotations

import argparse

import numpy as np

from gpdp.agents.gpdp import GPDPPolicy, Guidance, guidance_weight
from gpdp.checkpoint import atomic_write_json, read_json
from gpdp.envs import default_shift, make_env
from gpdp.evaluation import episode_seed


def run(path: str, episodes: int, mode: str | None, variance: str = "beta", env_id: str | None = None) -> dict:
    if env_id is None:  # the task the agent was trained on
        env_id = read_json(f"{path}/agent.json", "agent record").get("env_id", "Walker2d-v5")
    guided = GPDPPolicy.load(path, guidance=True, seed=0, guidance_mode=mode, sampler_variance=variance)
    plain = GPDPPolicy.load(path, guidance=False, seed=0, sampler_variance=variance)
    sp2 = float(Guidance.load(f"{path}/guidance.npz").gp.hyper.signal_variance)
    betas = np.asarray(guided.agent.schedule.betas)
    shift = default_shift(env_id)
    out: dict = {"policy": path, "env_id": env_id, "guidance_mode": guided.guidance_mode, "sampler_variance": variance,
                 "signal_variance": sp2,
                 "betas": betas.tolist(), "conditions": {}}
    half = 0.5 * (guided.high - guided.low)
    for cond in ("normal", "shifted"):
        rows = []
        for n in range(episodes):
            env = make_env(env_id, shift=shift if cond == "shifted" else None)
            obs, _ = env.reset(seed=episode_seed(n))
            guided.seed(n)
            plain.seed(n)
            for t in range(1000):
                o = obs[None].astype(np.float32)
                mu, var = guided.gp_posterior(o)
                a = guided.act(o)
                a_plain = plain.act(o)
                a_n = (a - guided.low) / half - 1.0  # normalised like the GP targets
                w_last = float(np.asarray(guidance_weight(var, betas[0], sp2, guided.guidance_mode))[0])
                rows.append({"episode": n, "t": t, "var_ratio": float(var[0] / sp2), "weight_last_step": w_last,
                             "dist_to_gp_mean": float(np.linalg.norm(a_n[0] - mu[0])),
                             "dist_to_unguided": float(np.linalg.norm((a[0] - a_plain[0]) / half)),
                             "action_norm": float(np.linalg.norm(a_n[0]))})
                obs, r, term, trunc, _ = env.step(a[0])
                if term or trunc:
                    break
            env.close()
        phases = {"t<=300": lambda t: t <= 300, "301..399": lambda t: 301 <= t <= 399, "t>=400": lambda t: t >= 400}
        summary = {}
        for name, sel in phases.items():
            sub = [r for r in rows if sel(r["t"])]
            if sub:
                summary[name] = {"steps": len(sub), **{k: float(np.mean([r[k] for r in sub]))
                                                        for k in ("var_ratio", "weight_last_step",
                                                                  "dist_to_gp_mean", "dist_to_unguided",
                                                                  "action_norm")},
                                 "frac_var_ratio_above_0.5": float(np.mean([r["var_ratio"] > 0.5 for r in sub]))}
        out["conditions"][cond] = {"summary": summary, "steps": len(rows)}
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("path")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--guidance-mode", default=None, choices=("eq6", "confidence"))
    ap.add_argument("--sampler-variance", default="beta", choices=("beta", "posterior"))
    ap.add_argument("--env", default=None, help="task (default: the one the agent was trained on)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    res = run(a.path, a.episodes, a.guidance_mode, a.sampler_variance, a.env)
    print(f"sigma_p^2 = {res['signal_variance']:.4g}; betas (step 1..N) = "
          + ", ".join(f"{b:.3g}" for b in res["betas"]))
    print("condition  phase      steps  var/sp2  P(var/sp2>0.5)  w(last step)  |a-mu_gp|  |a-a_unguided|  |a|")
    for cond, c in res["conditions"].items():
        for ph, s in c["summary"].items():
            print(f"{cond:9}  {ph:9} {s['steps']:6d}  {s['var_ratio']:7.3f}  {s['frac_var_ratio_above_0.5']:14.2f}"
                  f"  {s['weight_last_step']:12.3f}  {s['dist_to_gp_mean']:9.3f}  {s['dist_to_unguided']:14.3f}"
                  f"  {s['action_norm']:.3f}")
    if a.out:
        atomic_write_json(a.out, res)
