"""Environments: `make_env` for any continuous-control Gymnasium task and the actuator-failure shift.

The shifted condition of docs/protocol.md: on Walker2d the actions of joints 3, 4, 5 (the left
thigh, leg and foot) are forced to 0 for every step t with 300 < t < 400 (t counts environment steps
from 0 within the episode, so steps 301..399, 99 steps), and the episode ignores `terminated` and runs
until the time limit truncates it.
"""

from __future__ import annotations

import contextlib
import sys
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from gpdp.errors import GPDPError


@dataclass(frozen=True)
class ActuatorFailureConfig:
    """Parameters of the actuator-failure shift (defaults: the paper's Walker2d protocol)."""

    joints: tuple[int, ...] = (3, 4, 5)
    """Action indices forced to `value` during the failure (Walker2d: 3-5 are the left leg)."""
    first_step: int = 301
    """First failed step, 0-based within the episode (the protocol's `300 < t`)."""
    num_steps: int = 99
    """Number of consecutive failed steps (the protocol's `t < 400` gives 99)."""
    ignore_termination: bool = True
    """Ignore `terminated` so every episode runs to the time limit (the protocol's shifted condition)."""
    value: float = 0.0
    """Value the failed actuators receive."""

    def __post_init__(self):
        from gpdp.config import check_field_types

        check_field_types(self)  # joints=("3",) failed in the wrapper with a TypeError
        if any(j < 0 for j in self.joints) or len(set(self.joints)) != len(self.joints):
            raise GPDPError(f"actuator failure joints must be distinct action indices >= 0, got {list(self.joints)}")
        if self.first_step < 0 or self.num_steps < 0:
            raise GPDPError("actuator failure first_step and num_steps must be >= 0")
        if not np.isfinite(self.value):
            raise GPDPError(f"actuator failure value must be a finite number, got {self.value}")

    def failed(self, t: int) -> bool:
        """Whether step t (0-based) lies inside the failure window."""
        return self.first_step <= t < self.first_step + self.num_steps

    def to_dict(self) -> dict:
        return {
            "joints": list(self.joints),
            "first_step": self.first_step,
            "num_steps": self.num_steps,
            "ignore_termination": self.ignore_termination,
            "value": self.value,
        }


# The actuators that fail by default in each supported MuJoCo task (Gymnasium v5 action orders), for the
# protocol's window (steps 301-399): one limb, chosen for the kind of shift it makes. Walker2d's is the
# protocol's: it falls and can get up on the other leg. Hopper's only leg loses its knee and foot: it falls too
# and must recover with all three joints afterwards. HalfCheetah cannot fall (no termination), so its front leg
# makes a slow-down instead, the other kind of shift. Ant's is ours and untested by a campaign.
DEFAULT_FAILED_JOINTS: dict[str, tuple[tuple[int, ...], str]] = {
    "Walker2d": ((3, 4, 5), "left thigh, leg and foot (docs/protocol.md)"),
    "Hopper": ((1, 2), "leg and foot"),
    "HalfCheetah": ((3, 4, 5), "front thigh, shin and foot"),
    "Ant": ((0, 1), "hip and ankle of one leg"),
}


# observation index of the forward (x) velocity of the planar runners: after qpos[1:] come the velocities, x
# first (observation 1 is the torso's pitch in all three)
FORWARD_SPEED_INDEX: dict[str, int] = {"HalfCheetah": 8, "Hopper": 5, "Walker2d": 8}


def _task_name(env_id: str) -> str:
    """The key of DEFAULT_FAILED_JOINTS: the id's name before `-v`, without a namespace."""
    return env_id.split("-v")[0].split("/")[-1]


def forward_speed_index(env_id: str) -> int | None:
    """The observation index of a planar runner's forward velocity (FORWARD_SPEED_INDEX), None for other tasks."""
    return FORWARD_SPEED_INDEX.get(_task_name(env_id))


def default_failed_joints(env_id: str) -> tuple[int, ...]:
    """The default failed actuators for `env_id` (its name before `-v`), or a GPDPError saying what to pass."""
    name = _task_name(env_id)
    if name not in DEFAULT_FAILED_JOINTS:
        raise GPDPError(f"no default actuator failure for {env_id} (defaults exist for "
                        f"{', '.join(DEFAULT_FAILED_JOINTS)}); pass --shift-joints I,J with action indices of "
                        f"{env_id} to fail")
    return DEFAULT_FAILED_JOINTS[name][0]


def default_shift(env_id: str) -> ActuatorFailureConfig:
    """The protocol's failure (steps 301..399, termination ignored) on `env_id`'s default actuators."""
    return ActuatorFailureConfig(joints=default_failed_joints(env_id))


def failure_label(env_id: str, joints) -> str:
    """Words for a failure: the limb when `joints` are the task's default, else the action indices."""
    default = DEFAULT_FAILED_JOINTS.get(_task_name(env_id))
    if default is not None and tuple(joints) == default[0]:
        return default[1].split(" (")[0]
    return "actions " + ", ".join(str(j) for j in joints)


class ActuatorFailure(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Zero (or set to `value`) some action components during a window of steps within each episode.

    `info["actuator_failure"]` says whether the step just taken was inside the window. With
    `ignore_termination`, `terminated` is always reported as False (the underlying simulation keeps
    going), so episodes end only by truncation.
    """

    def __init__(self, env: gym.Env, config: ActuatorFailureConfig = ActuatorFailureConfig()):
        gym.utils.RecordConstructorArgs.__init__(self, config=config)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise GPDPError(f"actuator failure needs a continuous (Box) action space, got {env.action_space}")
        act_dim = env.action_space.shape[0]
        bad = [j for j in config.joints if not 0 <= j < act_dim]
        if bad:
            raise GPDPError(f"actuator failure joints {bad} are outside the action dimension {act_dim}")
        self.config = config
        self._joints = np.asarray(config.joints, dtype=np.int64)
        self._t = 0

    def reset(self, **kwargs):
        self._t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        failed = self.config.failed(self._t)
        if failed:
            action = np.array(action, dtype=self.env.action_space.dtype, copy=True)
            action[self._joints] = self.config.value
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        info = dict(info)
        info["actuator_failure"] = failed
        if self.config.ignore_termination:
            terminated = False
        return obs, reward, terminated, truncated, info


@dataclass(frozen=True)
class EnvSpec:
    """What a dataset or agent needs to know about an environment."""

    env_id: str
    obs_dim: int
    action_dim: int
    action_low: np.ndarray = field(repr=False)
    action_high: np.ndarray = field(repr=False)
    max_episode_steps: int | None


# MuJoCo 3.3+ warns on every compile of a model file that uses `settotalmass`, as Gymnasium's HalfCheetah does;
# the warning is about Gymnasium's asset, not about anything a user can change, so making the task drops it
_ASSET_DEPRECATIONS = ("compiler attribute 'settotalmass' is deprecated",)


@contextlib.contextmanager
def _without_asset_deprecation_warnings():
    """MuJoCo's warnings while a Gymnasium model compiles, less the known deprecations of Gymnasium's assets
    (`_ASSET_DEPRECATIONS`); every other warning goes where it went before (or to stderr, as MuJoCo prints it)."""
    try:
        import mujoco
        previous = mujoco.get_mju_user_warning()
    except (ImportError, AttributeError):
        yield
        return

    def forward(message: str) -> None:
        if message.startswith(_ASSET_DEPRECATIONS):
            return
        if previous is not None:
            previous(message)
        else:
            sys.stderr.write(f"\nWARNING: {message}\n\n")

    mujoco.set_mju_user_warning(forward)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def check_failure(shift: ActuatorFailureConfig, env: gym.Env) -> None:
    """A failure window that starts inside the episode: one past the time limit would score the normal condition
    under the shifted one's name. (ActuatorFailure checks the joints.)"""
    horizon = env.spec.max_episode_steps if env.spec is not None else None
    if horizon is not None and shift.first_step >= horizon:
        raise GPDPError(f"the failure starts at step {shift.first_step}, but {env.spec.id}'s episodes end after "
                        f"{horizon} steps: nothing would fail (--shift-start must be below {horizon})")


def make_env(env_id: str, seed: int | None = None, shift: ActuatorFailureConfig | None = None,
             **kwargs) -> gym.Env:
    """Make a continuous-control Gymnasium environment, optionally with the actuator-failure shift.

    `seed` seeds the action space; episodes are seeded by `env.reset(seed=...)` as usual.
    """
    try:
        with _without_asset_deprecation_warnings():
            env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise GPDPError(f"cannot make environment {env_id!r}: {exc}") from None
    except ModuleNotFoundError as exc:
        raise GPDPError(f"cannot make environment {env_id!r}: missing module {exc.name}") from None
    if not isinstance(env.action_space, gym.spaces.Box) or not isinstance(env.observation_space, gym.spaces.Box):
        env.close()
        raise GPDPError(f"{env_id} is not a continuous-control task (needs Box observations and actions)")
    if shift is not None:
        try:
            check_failure(shift, env)
        except GPDPError:
            env.close()
            raise
        env = ActuatorFailure(env, shift)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def env_spec(env_id: str) -> EnvSpec:
    env = make_env(env_id)
    try:
        return EnvSpec(
            env_id=env_id,
            obs_dim=int(np.prod(env.observation_space.shape)),
            action_dim=int(env.action_space.shape[0]),
            action_low=np.asarray(env.action_space.low, dtype=np.float32),
            action_high=np.asarray(env.action_space.high, dtype=np.float32),
            max_episode_steps=env.spec.max_episode_steps if env.spec else None,
        )
    finally:
        env.close()


# D4RL reference returns (Fu et al. 2020) for the normalised score 100 (R - random) / (expert - random).
# Measured on older MuJoCo versions of these tasks: only indicative on the v5 environments.
D4RL_REFERENCE = {
    "Walker2d": (1.629008, 4592.3),
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Ant": (-325.6, 3879.7),
}


def d4rl_reference(env_id: str) -> tuple[float, float] | None:
    return D4RL_REFERENCE.get(env_id.split("-")[0])


def normalized_score(env_id: str, ret: float) -> float | None:
    ref = d4rl_reference(env_id)
    if ref is None:
        return None
    lo, hi = ref
    return 100.0 * (ret - lo) / (hi - lo)
