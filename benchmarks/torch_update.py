"""The GPDP and Diffusion-QL updates in PyTorch eager mode beside ours, timed interleaved in one process.

The same networks as gpdp (paper section 3 / docs/protocol.md: 3 x 256 Mish MLPs, the 16-wide sinusoidal step
embedding through 32 -> 16, twin Q, V), batch 256, Adam 3e-4, the same losses (eq. 4; IQL eqs. 12-13 with
expectile 0.7; Diffusion-QL's BC + normalised Q through the 5-step chain, grad-norm clip 5, EMA actor), on
random data of Walker2d's shape (17-d states, 6-d actions). PyTorch runs as its users write it: modules,
torch.optim.Adam (foreach), eager; `torch-bf16` is the same code under torch.autocast("cpu", bfloat16)
(oneDNN's AMX matmuls). Ours: `gpdp.bench.update_steps_per_s` (jitted, lax.scan over 500 / 100 updates)
with --matmul-precision float32 and bfloat16. torch is a benchmark-only dependency:

    pip install torch   # CPU wheel
    python benchmarks/torch_update.py [--rounds 3] [--out results/bench/torch_update.json]

Run with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

OBS, ACT, HID, STEPS, BATCH = 17, 6, 256, 5, 256


def vp_alpha_bars(n: int = STEPS, beta_min: float = 0.1, beta_max: float = 10.0):
    i = np.arange(1, n + 1, dtype=np.float64)
    alphas = np.exp(-beta_min / n - 0.5 * (beta_max - beta_min) * (2 * i - 1) / n**2)
    return (torch.tensor(1 - alphas, dtype=torch.float32), torch.tensor(alphas, dtype=torch.float32),
            torch.tensor(np.cumprod(alphas), dtype=torch.float32))


def mlp(inp: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, HID), nn.Mish(), nn.Linear(HID, HID), nn.Mish(), nn.Linear(HID, HID),
                         nn.Mish(), nn.Linear(HID, out))


class NoiseNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.time = nn.Sequential(nn.Linear(16, 32), nn.Mish(), nn.Linear(32, 16))
        self.net = mlp(OBS + ACT + 16, ACT)
        self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(8) / 8))

    def forward(self, obs, a, step):
        args = (step + 1).float()[:, None] * self.freqs[None]
        t = self.time(torch.cat([args.sin(), args.cos()], -1))
        return self.net(torch.cat([obs, a, t], -1))


class TwinQ(nn.Module):
    def __init__(self):
        super().__init__()
        self.q1, self.q2 = mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)

    def forward(self, obs, a):
        x = torch.cat([obs, a], -1)
        return self.q1(x)[:, 0], self.q2(x)[:, 0]


def polyak(target: nn.Module, online: nn.Module, rate: float) -> None:
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), rate)


class Data:
    def __init__(self, n: int = 100_000, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.obs, self.next_obs = torch.randn(n, OBS, generator=g), torch.randn(n, OBS, generator=g)
        self.act = torch.rand(n, ACT, generator=g) * 2 - 1
        self.rew, self.term = torch.randn(n, generator=g), torch.zeros(n)

    def batch(self):
        i = torch.randint(0, len(self.obs), (BATCH,))
        return self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.term[i]


class TorchGPDP:
    def __init__(self):
        self.noise, self.q, self.v = NoiseNet(), TwinQ(), mlp(OBS, 1)
        self.target_q = TwinQ()
        self.target_q.load_state_dict(self.q.state_dict())
        self.opts = [torch.optim.Adam(m.parameters(), lr=3e-4) for m in (self.noise, self.q, self.v)]
        self.betas, self.alphas, self.ab = vp_alpha_bars()

    def update(self, b):
        obs, act, rew, next_obs, term = b
        step = torch.randint(0, STEPS, (BATCH,))
        eps = torch.randn(BATCH, ACT)
        ab = self.ab[step][:, None]
        loss = F.mse_loss(self.noise(obs, ab.sqrt() * act + (1 - ab).sqrt() * eps, step), eps)
        self.opts[0].zero_grad()
        loss.backward()
        self.opts[0].step()
        with torch.no_grad():
            q_t = torch.minimum(*self.target_q(obs, act))
        diff = q_t - self.v(obs)[:, 0]
        v_loss = (torch.where(diff < 0, 0.3, 0.7) * diff**2).mean()
        self.opts[2].zero_grad()
        v_loss.backward()
        self.opts[2].step()
        with torch.no_grad():
            y = rew + 0.99 * (1 - term) * self.v(next_obs)[:, 0]
        q1, q2 = self.q(obs, act)
        q_loss = ((q1 - y) ** 2 + (q2 - y) ** 2).mean()
        self.opts[1].zero_grad()
        q_loss.backward()
        self.opts[1].step()
        polyak(self.target_q, self.q, 0.005)


class TorchDQL:
    def __init__(self):
        self.actor, self.ema, self.q, self.target_q = NoiseNet(), NoiseNet(), TwinQ(), TwinQ()
        self.ema.load_state_dict(self.actor.state_dict())
        self.target_q.load_state_dict(self.q.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.q_opt = torch.optim.Adam(self.q.parameters(), lr=3e-4)
        self.betas, self.alphas, self.ab = vp_alpha_bars()
        self.steps = 0

    def sample(self, net, obs):
        a = torch.randn(obs.shape[0], ACT)
        for i in range(STEPS - 1, -1, -1):
            step = torch.full((obs.shape[0],), i, dtype=torch.long)
            eps = net(obs, a, step)
            a = (a - self.betas[i] / (1 - self.ab[i]).sqrt() * eps) / self.alphas[i].sqrt()
            if i > 0:
                a = a + self.betas[i].sqrt() * torch.randn_like(a)
        return a.clamp(-1, 1)

    def update(self, b):
        obs, act, rew, next_obs, term = b
        with torch.no_grad():
            y = rew + 0.99 * (1 - term) * torch.minimum(*self.target_q(next_obs, self.sample(self.ema, next_obs)))
        q1, q2 = self.q(obs, act)
        c_loss = ((q1 - y) ** 2 + (q2 - y) ** 2).mean()
        self.q_opt.zero_grad()
        c_loss.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), 5.0)
        self.q_opt.step()
        step = torch.randint(0, STEPS, (BATCH,))
        eps = torch.randn(BATCH, ACT)
        ab = self.ab[step][:, None]
        bc = F.mse_loss(self.actor(obs, ab.sqrt() * act + (1 - ab).sqrt() * eps, step), eps)
        qa, qb = self.q(obs, self.sample(self.actor, obs))
        if torch.rand(()) < 0.5:
            qa, qb = qb, qa
        loss = bc - qa.mean() / qb.abs().mean().detach()
        self.actor_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), 5.0)
        self.actor_opt.step()
        self.steps += 1
        if self.steps % 5 == 0:
            polyak(self.ema, self.actor, 0.005)
        polyak(self.target_q, self.q, 0.005)


def torch_rate(agent, data: Data, updates: int, repeats: int, bf16: bool) -> float:
    def run():
        for _ in range(updates):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                agent.update(data.batch())

    run()  # warm-up (oneDNN primitive creation)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return updates / statistics.median(times)


def jax_rate(kind: str, precision: str, repeats: int) -> float:
    from gpdp.bench import update_steps_per_s

    if kind == "gpdp":
        from gpdp.agents.gpdp import GPDP, GPDPConfig

        return update_steps_per_s(GPDP(GPDPConfig(matmul_precision=precision), OBS, ACT), BATCH, 500, repeats)
    from gpdp.agents.diffusion_ql import DQL, DQLConfig

    return update_steps_per_s(DQL(DQLConfig(matmul_precision=precision), OBS, ACT), BATCH, 100, repeats)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of every variant")
    ap.add_argument("--repeats", type=int, default=3, help="timed chunks per variant and round (median)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    import jax

    from gpdp import kernels

    torch.manual_seed(0)
    data = Data()
    agents = {"gpdp": TorchGPDP(), "dql": TorchDQL()}
    res: dict = {}
    variants = {
        "torch-eager": lambda kind, updates: torch_rate(agents[kind], data, updates, args.repeats, False),
        "torch-eager-bf16": lambda kind, updates: torch_rate(agents[kind], data, updates, args.repeats, True),
        "gpdp-float32": lambda kind, updates: jax_rate(kind, "float32", args.repeats),
        "gpdp-bfloat16": lambda kind, updates: jax_rate(kind, "bfloat16", args.repeats),
    }
    for _ in range(args.rounds):
        for kind, updates in (("gpdp", 100), ("dql", 30)):
            for name, fn in variants.items():
                rate = round(fn(kind, updates), 1)
                res.setdefault(kind, {}).setdefault(name, []).append(rate)
                print(f"{kind:5s} {name:17s} {rate:7.1f} updates/s", flush=True)
    summary = {kind: {name: statistics.median(v) for name, v in d.items()} for kind, d in res.items()}
    for d in summary.values():
        d["bfloat16_over_torch_eager"] = round(d["gpdp-bfloat16"] / d["torch-eager"], 2)
        d["float32_over_torch_eager"] = round(d["gpdp-float32"] / d["torch-eager"], 2)
        d["bfloat16_over_torch_eager_bf16"] = round(d["gpdp-bfloat16"] / d["torch-eager-bf16"], 2)
    report = {"command": "python benchmarks/torch_update.py " + f"--rounds {args.rounds} --repeats {args.repeats}",
              "machine": {"cpus": __import__("os").cpu_count(), "processor": platform.processor(),
                          "jax": jax.__version__, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                          "bf16_matmul": kernels.acceleration()},
              "updates_per_s": res, "medians": summary}
    print(json.dumps(summary, indent=1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".part")
        tmp.write_text(json.dumps(report, indent=1) + "\n")
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
