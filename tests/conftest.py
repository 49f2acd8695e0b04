import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


def pytest_collection_modifyitems(config, items):
    """Files with the most `slow` tests first, every file's tests in their own order. `--dist loadfile` hands
    files to the two workers in this order as each becomes free: the longest files first, so that the last ones
    handed out are short (alphabetically the sweep's stop/resume tests came last, and one worker could be left
    running them alone while the other idled)."""
    def file_of(item):
        return item.nodeid.split("::")[0]

    slow: dict[str, int] = {}
    for item in items:
        slow[file_of(item)] = slow.get(file_of(item), 0) + (item.get_closest_marker("slow") is not None)
    rank = {f: i for i, f in enumerate(sorted(slow, key=lambda f: -slow[f]))}  # sorted() is stable
    items.sort(key=lambda item: rank[file_of(item)])


@pytest.fixture(scope="session")
def tiny_sac_dir(tmp_path_factory):
    """An untrained (randomly initialised) SAC actor for Walker2d-v5 saved as a policy checkpoint."""
    from gpdp.agents.sac import SAC, SACConfig, save_policy
    from gpdp.envs import env_spec

    es = env_spec("Walker2d-v5")
    cfg = SACConfig(hidden=(32, 32))
    agent = SAC(cfg, es.obs_dim, es.action_dim)
    state = agent.init(jax.random.PRNGKey(0))
    d = tmp_path_factory.mktemp("sac")
    save_policy(d, state.actor, cfg, es.obs_dim, es.action_dim, es.action_low, es.action_high, step=0)
    return d


def make_dataset(n_episodes=4, ep_len=5, obs_dim=3, act_dim=2, seed=0, **meta):
    from gpdp.data import OfflineDataset

    rng = np.random.default_rng(seed)
    n = n_episodes * ep_len
    obs = rng.normal(size=(n + n_episodes, obs_dim)).astype(np.float32)
    observations, next_observations = [], []
    for e in range(n_episodes):
        o = obs[e * (ep_len + 1):(e + 1) * (ep_len + 1)]
        observations.append(o[:-1])
        next_observations.append(o[1:])
    term = np.zeros(n, bool)
    trunc = np.zeros(n, bool)
    term[ep_len - 1::ep_len] = True
    trunc[-1] = True
    term[-1] = False
    actions = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    arrays = dict(observations=np.concatenate(observations), actions=actions,
                  rewards=rng.normal(size=n).astype(np.float32), next_observations=np.concatenate(next_observations),
                  terminations=term, truncations=trunc)
    md = {"env_id": None, "action_low": [-1.0] * act_dim, "action_high": [1.0] * act_dim, **meta}
    return OfflineDataset.from_arrays(arrays, md)
