"""Environment steps per second of `gpdp collect sac` versus stable-baselines3's SAC, same settings
(two hidden layers of 256, batch 256, 10k random warm-up steps, one update per step), over the steps
after warm-up (our clock starts 1000 steps after warm-up, once the update is compiled).

    python benchmarks/sac_speed.py --ours            # in the gpdp environment
    python benchmarks/sac_speed.py --sb3             # in an environment with stable-baselines3 + torch:
        python3 -m venv /tmp/sb3venv && /tmp/sb3venv/bin/pip install torch==2.13.0 stable-baselines3==2.9.2 \
            "gymnasium[mujoco]" && /tmp/sb3venv/bin/python benchmarks/sac_speed.py --sb3
Run them one after the other with nothing else on the machine. `--ours` uses the XLA setting that
`gpdp collect sac` uses (gpdp/xla.py); `--ours --multi-thread-matmul` measures without it.
"""

import argparse
import tempfile
import time


def ours(steps: int) -> float:
    from gpdp.agents.sac import SACConfig, train_sac

    cfg = SACConfig(total_steps=10_000 + 1000 + steps, eval_every=10**9, checkpoint_every=10**9)
    with tempfile.TemporaryDirectory() as d:
        res = train_sac(cfg, d + "/run", progress=False)
    return res["steps_per_s_after_warmup"]


def sb3(steps: int) -> float:
    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    class Clock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t = None

        def _on_step(self):
            if self.num_timesteps == 11_000:
                self.t = time.perf_counter()
            return True

    env = gym.make("Walker2d-v5")
    model = SAC("MlpPolicy", env, learning_starts=10_000, batch_size=256, buffer_size=1_000_000, train_freq=1,
                gradient_steps=1, policy_kwargs={"net_arch": [256, 256]}, seed=0, device="cpu", verbose=0)
    clock = Clock()
    model.learn(total_timesteps=11_000 + steps, callback=clock)
    return steps / (time.perf_counter() - clock.t)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--ours", action="store_true")
    ap.add_argument("--sb3", action="store_true")
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--multi-thread-matmul", action="store_true",
                    help="ours: keep XLA's multi-threaded matmuls instead of what `gpdp collect sac` sets")
    a = ap.parse_args()
    if a.ours and not a.multi_thread_matmul:
        from gpdp.xla import prefer_single_threaded_matmuls

        prefer_single_threaded_matmuls()
    if a.ours:
        print(f"gpdp SAC: {ours(a.steps):.1f} env steps/s over {a.steps} steps after warm-up")
    if a.sb3:
        print(f"stable-baselines3 SAC: {sb3(a.steps):.1f} env steps/s over {a.steps} steps after warm-up")
