import gymnasium as gym
import numpy as np
import pytest

from gpdp.envs import ActuatorFailure, ActuatorFailureConfig, make_env
from gpdp.errors import GPDPError


class RecordActions(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.seen = []

    def step(self, action):
        self.seen.append(np.array(action, copy=True))
        return self.env.step(action)


def test_failure_window_is_exactly_the_protocol():
    inner = RecordActions(gym.make("Walker2d-v5"))
    env = ActuatorFailure(inner)
    env.reset(seed=0)
    commanded = np.linspace(0.1, 0.6, 6).astype(np.float32)
    flags = []
    for _t in range(1000):
        _, _, terminated, truncated, info = env.step(commanded)
        flags.append(info["actuator_failure"])
        assert not terminated
        if truncated:
            break
    seen = np.stack(inner.seen)
    assert len(seen) == 1000
    failed_steps = [t for t in range(1000) if 300 < t < 400]
    assert np.flatnonzero(flags).tolist() == failed_steps
    assert len(failed_steps) == 99
    for t in range(1000):
        if 300 < t < 400:
            np.testing.assert_array_equal(seen[t, 3:], 0.0)
        else:
            np.testing.assert_array_equal(seen[t, 3:], commanded[3:])
        np.testing.assert_array_equal(seen[t, :3], commanded[:3])  # joints 0-2 are never touched


def test_failure_parameters_and_reset():
    cfg = ActuatorFailureConfig(joints=(0,), first_step=2, num_steps=3, value=0.5)
    inner = RecordActions(gym.make("Walker2d-v5"))
    env = ActuatorFailure(inner, cfg)
    for _ in range(2):  # the window restarts with every episode
        inner.seen.clear()
        env.reset(seed=1)
        for _t in range(7):
            env.step(np.zeros(6, np.float32))
        col = np.stack(inner.seen)[:, 0]
        np.testing.assert_array_equal(col, [0, 0, 0.5, 0.5, 0.5, 0, 0])


def test_shifted_ignores_termination_with_same_rewards_as_unhealthy_disabled():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(1000, 6)).astype(np.float32)
    a = make_env("Walker2d-v5", shift=ActuatorFailureConfig())
    b = make_env("Walker2d-v5", shift=ActuatorFailureConfig(), terminate_when_unhealthy=False)
    a.reset(seed=3)
    b.reset(seed=3)
    ra, rb = [], []
    for act in actions:
        ra.append(a.step(act)[1])
        rb.append(b.step(act)[1])
    np.testing.assert_array_equal(ra, rb)


def test_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    env = ActuatorFailure(gym.make("Walker2d-v5").unwrapped)
    check_env(env, skip_render_check=True)


def test_bad_joint_and_unknown_env():
    with pytest.raises(GPDPError, match="outside the action dimension"):
        make_env("Walker2d-v5", shift=ActuatorFailureConfig(joints=(7,)))
    with pytest.raises(GPDPError, match="cannot make environment"):
        make_env("NoSuchEnv-v0")
    with pytest.raises(GPDPError, match="not a continuous-control"):
        make_env("CartPole-v1")


def test_other_continuous_envs_work():
    env = make_env("Hopper-v5", shift=ActuatorFailureConfig(joints=(0, 1)))
    env.reset(seed=0)
    env.step(env.action_space.sample())


def test_making_halfcheetah_prints_no_gymnasium_asset_deprecation_but_other_warnings_pass(capfd):
    """Gymnasium's HalfCheetah model uses `settotalmass`, which MuJoCo 3.3+ warns about on every compile: the
    task is made silently, MuJoCo's handler is restored after, and any other warning still reaches stderr."""
    import mujoco

    from gpdp.envs import _without_asset_deprecation_warnings

    before = mujoco.get_mju_user_warning()
    make_env("HalfCheetah-v5").close()
    assert "settotalmass" not in capfd.readouterr().err
    assert mujoco.get_mju_user_warning() is before
    with _without_asset_deprecation_warnings():
        handler = mujoco.get_mju_user_warning()
        handler("compiler attribute 'settotalmass' is deprecated and will be removed")
        handler("something else went wrong")
    err = capfd.readouterr().err
    assert "something else went wrong" in err and "settotalmass" not in err


def test_failure_label_names_the_default_limb_or_the_actions():
    from gpdp.envs import failure_label

    assert failure_label("Walker2d-v5", (3, 4, 5)) == "left thigh, leg and foot"
    assert failure_label("Hopper-v5", [1, 2]) == "leg and foot"
    assert failure_label("Hopper-v5", (0,)) == "actions 0"
    assert failure_label("Swimmer-v5", (0, 1)) == "actions 0, 1"
