"""`gpdp render`: a real offscreen render in a fresh process (mujoco picks its GL back-end at import)."""

import subprocess
import sys

import numpy as np
import pytest

PIL = pytest.importorskip("PIL")
pytest.importorskip("imageio")


def _body_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.sum((r - g > 40) & (b - g > 20)))  # the walker's magenta torso and thighs (floor: grey/green)


def test_render_gif_marks_the_failure_and_the_camera_tracks_the_walker(tmp_path):
    out = tmp_path / "w.gif"
    cmd = [sys.executable, "-m", "gpdp.cli", "render", "--policy", "random", "--condition", "shifted",
           "--max-steps", "330", "--every", "10", "--width", "160", "--height", "120", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    from PIL import Image

    im = Image.open(out)
    frames = []
    for i in range(im.n_frames):
        im.seek(i)
        frames.append(np.asarray(im.convert("RGB")))
    assert len(frames) == 33  # steps 0, 10, ..., 320
    banner = [f[-10, 2] for f in frames]  # bottom-left pixel: red banner while the leg is off (t >= 301)
    red = [bool(p[0] > 150 and p[1] < 60 and p[2] < 60) for p in banner]
    assert red == [t >= 301 for t in range(0, 330, 10)]
    # the walker is in the picture (GIF palettes vary per frame, so count most frames, not all)
    assert sum(_body_pixels(f) > 10 for f in frames) >= 0.9 * len(frames)
    # same command twice: the same file (seeded policy and episode)
    out2 = tmp_path / "w2.gif"
    subprocess.run(cmd[:-1] + [str(out2)], capture_output=True, text=True, timeout=300, check=True)
    assert out.read_bytes() == out2.read_bytes()


def test_tracking_camera_follows_a_displaced_walker(tmp_path):
    script = """
import os, sys
os.environ.setdefault("MUJOCO_GL", "egl")
import gymnasium as gym, numpy as np
from gpdp.render import _frame_source
env = gym.make("Walker2d-v5", render_mode="rgb_array", width=160, height=120)
env.reset(seed=0)
grab, close = _frame_source(env, 160, 120)
base = env.unwrapped
near = grab()
qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
qpos[0] += 25.0
base.set_state(qpos, qvel)
far = grab()
free = env.render()
close(); env.close()
np.savez(sys.argv[1], near=near, far=far, free=free)
"""
    f = tmp_path / "frames.npz"
    res = subprocess.run([sys.executable, "-c", script, str(f)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    d = np.load(f)
    assert _body_pixels(d["near"]) > 20 and _body_pixels(d["far"]) > 20
    assert _body_pixels(d["free"]) == 0  # the free camera stayed behind: what the tracking camera fixes


def test_render_uses_the_tasks_own_failure(tmp_path):
    # render_episode without a shift (as `gpdp reproduce --env Hopper-v5` calls it for its GIF) fails the task's
    # own default joints: Hopper has 3 actions, so Walker2d's (3-5) would not exist there
    script = """
import os, sys
os.environ.setdefault("MUJOCO_GL", "egl")
from pathlib import Path
from gpdp.policies import load_policy
from gpdp.render import render_episode
policy = load_policy("random", "Hopper-v5", seed=0)
render_episode(policy, "Hopper-v5", "shifted", 0, Path(sys.argv[1]), width=160, height=120, every=10, max_steps=330)
"""
    out = tmp_path / "h.gif"
    res = subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    from PIL import Image

    im = Image.open(out)
    banner = []
    for i in range(im.n_frames):
        im.seek(i)
        p = np.asarray(im.convert("RGB"))[-10, 2]
        banner.append(bool(p[0] > 150 and p[1] < 60 and p[2] < 60))
    # the shifted condition ignores termination, so the fallen hopper is rendered on into the window
    assert banner == [t >= 301 for t in range(0, 330, 10)]
