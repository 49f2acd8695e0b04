"""`gpdp render`: one evaluation episode rendered offscreen to a GIF (or MP4), with the step counter and
the actuator-failure window marked, so that one can watch the walker fall and get up again."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gpdp.errors import GPDPError


def ensure_headless_gl() -> None:
    """Without a display, render with EGL (headless). Must run before mujoco is imported to take effect."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


def _frame_source(env, width: int, height: int):
    """A function returning the current frame: a MuJoCo tracking camera where the environment defines one.

    Gymnasium renders `rgb_array` frames with a free camera, which ignores the environment's `trackbodyid`,
    so a walker leaves the picture after a few metres. We render the same default camera configuration with
    the camera type set to tracking (public MuJoCo API); other environments use `env.render()`.
    """
    base = env.unwrapped
    cfg = dict(getattr(getattr(base, "mujoco_renderer", None), "default_cam_config", None) or {})
    if not (hasattr(base, "model") and hasattr(base, "data")) or cfg.get("trackbodyid", -1) < 0:
        return env.render, lambda: None
    import mujoco

    renderer = mujoco.Renderer(base.model, height=height, width=width)
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(base.model, cam)
    for key, value in cfg.items():
        if isinstance(value, np.ndarray):
            getattr(cam, key)[:] = value
        else:
            setattr(cam, key, value)
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING

    def frame():
        renderer.update_scene(base.data, camera=cam)
        return renderer.render()

    return frame, renderer.close


def render_episode(policy, env_id: str, condition: str, seed: int, out: Path, shift=None, width: int = 320,
                   height: int = 240, every: int = 2, fps: int = 30, max_steps: int | None = None,
                   progress: bool | None = None, episode_seeds: str = "protocol") -> dict:
    """Episode 0 of `gpdp evaluate --seed SEED --episode-seeds EPISODE_SEEDS` for this condition, as a video:
    its return is that record's episode 0 (gpdp.rows: an episode does not depend on the episodes beside it)."""
    ensure_headless_gl()
    import gymnasium as gym

    try:
        import imageio.v2  # noqa: F401
        from PIL import Image, ImageDraw
    except ImportError:
        raise GPDPError("render needs the video extra: pip install 'gpdp[video]'") from None
    from tqdm.auto import tqdm

    from gpdp.envs import (
        ActuatorFailure,
        _without_asset_deprecation_warnings,
        default_shift,
        failure_label,
    )
    from gpdp.evaluation import episode_seed

    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise GPDPError(f"render output must end in .gif or .mp4, got {out.name!r}")
    shift_cfg = None
    if condition == "shifted":  # the task's own failure unless one is given (as the evaluation does)
        shift_cfg = shift or default_shift(env_id)
        banner = f"ACTUATOR FAILURE: {failure_label(env_id, shift_cfg.joints)} off"
    try:
        with _without_asset_deprecation_warnings():
            env = gym.make(env_id, render_mode="rgb_array", width=width, height=height)
    except Exception as exc:  # rendering back-ends fail in many ways
        raise GPDPError(f"cannot create a rendering {env_id}: {exc}") from None
    if shift_cfg is not None:
        env = ActuatorFailure(env, shift_cfg)
    if hasattr(policy, "seed"):
        policy.seed(seed)
    obs, _ = env.reset(seed=episode_seed(0, seed, episode_seeds))
    try:
        grab, close_renderer = _frame_source(env, width, height)
    except Exception as exc:  # rendering back-ends fail in many ways
        env.close()
        raise GPDPError(f"cannot render {env_id} offscreen: {exc}") from None
    frames, total, t = [], 0.0, 0
    horizon = max_steps or (env.spec.max_episode_steps if env.spec else 1000)
    bar = tqdm(total=horizon, desc="render", unit="step", disable=(None if progress is None else not progress))
    try:
        while True:
            a = np.asarray(policy.act(np.asarray(obs, np.float32)[None]))[0]
            failing = shift_cfg is not None and shift_cfg.failed(t)
            obs, r, term, trunc, _ = env.step(a)
            total += float(r)
            if t % every == 0:
                img = Image.fromarray(grab())
                draw = ImageDraw.Draw(img)
                draw.rectangle([0, 0, width, 18], fill=(0, 0, 0))
                draw.text((4, 3), f"step {t:4d}  return {total:7.1f}", fill=(255, 255, 255))
                if failing:
                    draw.rectangle([0, height - 20, width, height], fill=(200, 0, 0))
                    draw.text((4, height - 16), banner, fill=(255, 255, 255))
                frames.append(np.asarray(img))
            t += 1
            bar.update(1)
            if term or trunc or t >= horizon:
                break
    finally:
        bar.close()
        close_renderer()
        env.close()
    import imageio.v2 as imageio

    from gpdp.checkpoint import atomic_write

    if suffix == ".gif":
        atomic_write(out, lambda f: imageio.mimwrite(f, frames, format="GIF", duration=1000 * every / fps / 1000,
                                                     loop=0))
    else:
        try:
            atomic_write(out, lambda f: imageio.mimwrite(f, frames, format="FFMPEG", fps=fps // every))
        except (ValueError, RuntimeError, ImportError) as exc:
            raise GPDPError(f"MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg): {exc}") from None
    return {"steps": t, "return": total, "frames": len(frames), "out": str(out)}
