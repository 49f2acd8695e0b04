import os
import shutil
import tempfile

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("MUJOCO_GL", "egl")

# One XLA compilation cache for the whole test run, shared by the two pytest workers and every process they
# start (the `gpdp` commands of the CLI tests, the sweep's `--jobs` steps, Ray's workers), and removed at the
# end. Most tests train the same tiny networks in a new process or with new closures, and compiling them took
# most of each one's time (a tiny GPDP run: ~11 s compiling, <1 s for its 1000 updates). A cached executable
# is the one XLA compiled, so the parameters are the same (test_kill_9_then_resume_is_bit_identical trains its
# reference with the cache off). The folder is made per run, never reused: an executable compiled for one CPU
# must not be loaded on another.
_XLA_CACHE_VAR = "GPDP_TESTS_XLA_CACHE"
_OWN_XLA_CACHE = _XLA_CACHE_VAR not in os.environ  # the controller (or a run without workers) makes it
if _OWN_XLA_CACHE:
    os.environ[_XLA_CACHE_VAR] = tempfile.mkdtemp(prefix="gpdp-tests-xla-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_XLA_CACHE_VAR]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"  # the default, 1 s, would leave out the tiny nets
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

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


def pytest_unconfigure(config):
    if _OWN_XLA_CACHE:
        shutil.rmtree(os.environ[_XLA_CACHE_VAR], ignore_errors=True)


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
