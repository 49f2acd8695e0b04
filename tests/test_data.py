import json

import numpy as np
import pytest
from conftest import make_dataset

from gpdp.cli import main
from gpdp.data import SCHEMA_VERSION, OfflineDataset
from gpdp.errors import DatasetError, OutputExistsError


def test_episodes_returns_best_and_split():
    ds = make_dataset(n_episodes=6, ep_len=4)
    assert ds.num_episodes == 6
    rets = ds.episode_returns()
    manual = [float(np.sum(ds.rewards[i * 4:(i + 1) * 4], dtype=np.float64)) for i in range(6)]
    np.testing.assert_allclose(rets, manual)
    best = ds.best_episode()
    assert best.index == int(np.argmax(manual)) and len(best) == 4
    np.testing.assert_array_equal(best.observations, ds.observations[best.start:best.stop])
    train, val = ds.split(0.34, seed=0)
    assert train.num_episodes + val.num_episodes == 6 and val.num_episodes == 2
    assert len(train) + len(val) == len(ds)
    all_eps = {tuple(e.observations[0]) for e in train.episodes()} | {tuple(e.observations[0]) for e in val.episodes()}
    assert len(all_eps) == 6  # whole episodes, none split or lost


def test_incomplete_last_episode_counts():
    ds = make_dataset(n_episodes=2, ep_len=3)
    arrays = ds.arrays()
    arrays["truncations"] = np.zeros(6, bool)
    d2 = OfflineDataset.from_arrays(arrays, ds.metadata)
    assert d2.episode_ends.tolist() == [3, 6]


def test_save_load_round_trip_and_hash(tmp_path):
    ds = make_dataset(sources=None, seed=1, made_by="test", seed_used=1)
    p = ds.save(tmp_path / "d.npz")
    back = OfflineDataset.load(p)
    for k, v in ds.arrays().items():
        np.testing.assert_array_equal(back.arrays()[k], v)
    assert back.content_hash() == ds.content_hash()
    assert back.metadata["schema_version"] == SCHEMA_VERSION and back.metadata["made_by"] == "test"
    other = make_dataset(seed=2)
    assert other.content_hash() != ds.content_hash()


def test_save_refuses_overwrite(tmp_path):
    ds = make_dataset()
    p = ds.save(tmp_path / "d.npz")
    before = p.read_bytes()
    with pytest.raises(OutputExistsError, match="already exists"):
        make_dataset(seed=5).save(p)
    assert p.read_bytes() == before
    make_dataset(seed=5).save(p, force=True)
    assert p.read_bytes() != before


def test_a_dataset_file_not_named_npz_is_refused_before_anything_is_written(tmp_path, capsys):
    """`dataset convert d.npz out.h5` wrote a zip archive named .h5."""
    make_dataset().save(tmp_path / "d.npz")
    for dest in ("out.h5", "out", "out.npz.tmp"):
        assert main(["dataset", "convert", str(tmp_path / "d.npz"), str(tmp_path / dest)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"gpdp: error: {str(tmp_path / dest)!r}: a dataset file is a .npz archive and its name must "
                       "end in .npz (Minari's HDF5 format: minari:DATASET_ID)"], err
    assert sorted(q.name for q in tmp_path.iterdir()) == ["d.npz"]


def _write_npz(path, arrays, meta=None):
    payload = dict(arrays)
    if meta is not None:
        payload["__metadata__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(path, **payload)


def _bad_cases(tmp_path):
    ds = make_dataset()
    good = ds.arrays()
    meta = {"schema_version": 1, "action_low": [-1, -1], "action_high": [1, 1]}
    cases = {}

    def case(name, arrays, meta_=meta, msg=""):
        cases[name] = (arrays, meta_, msg)

    case("missing_field", {k: v for k, v in good.items() if k != "rewards"}, msg="missing field\\(s\\) rewards")
    case("lengths", {**good, "rewards": good["rewards"][:-1]}, msg="different lengths")
    nan = good["observations"].copy()
    nan[2, 1] = np.nan
    case("nan", {**good, "observations": nan}, msg="NaN value at transition 2")
    inf = good["rewards"].copy()
    inf[4] = np.inf
    case("inf", {**good, "rewards": inf}, msg="infinite value at transition 4")
    act = good["actions"].copy()
    act[3, 1] = 1.5
    case("action_bounds", {**good, "actions": act}, msg="outside the action space")
    case("empty", {k: v[:0] for k, v in good.items()}, msg="empty")
    case("future_schema", good, {**meta, "schema_version": SCHEMA_VERSION + 1}, msg="schema version 2, newer")
    case("dtype", {**good, "rewards": np.array(["a"] * len(good["rewards"]))}, msg="non-numeric dtype")
    return cases


@pytest.mark.parametrize("name", ["missing_field", "lengths", "nan", "inf", "action_bounds", "empty",
                                  "future_schema", "dtype"])
def test_validation_errors_cli(tmp_path, capsys, name):
    arrays, meta, msg = _bad_cases(tmp_path)[name]
    src = tmp_path / "bad.npz"
    _write_npz(src, arrays, meta)
    with pytest.raises(DatasetError, match=msg):
        OfflineDataset.load(src)
    dest = tmp_path / "out.npz"
    code = main(["dataset", "convert", str(src), str(dest)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("gpdp: error: ") and len(err.strip().splitlines()) == 1
    assert not dest.exists()


def test_missing_truncated_and_wrong_env(tmp_path, capsys):
    assert main(["dataset", "info", str(tmp_path / "nope.npz")]) == 2
    assert "not found" in capsys.readouterr().err
    p = make_dataset().save(tmp_path / "d.npz")
    data = p.read_bytes()
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or not an .npz"):
        OfflineDataset.load(trunc)
    assert main(["dataset", "info", str(trunc)]) == 2
    assert "truncated" in capsys.readouterr().err
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip at all")
    assert main(["dataset", "info", str(garbage)]) == 2
    # observation dim 3 versus Walker2d's 17
    assert main(["dataset", "info", str(p), "--env", "Walker2d-v5"]) == 2
    assert "dim 3 but Walker2d-v5 expects 17" in capsys.readouterr().err


def test_dataset_info_cli(tmp_path, capsys):
    ds = make_dataset(n_episodes=5, ep_len=4)
    ds.sources = np.repeat([0, 1], [8, 12]).astype(np.int8)
    ds.metadata["source_names"] = ["expert", "medium"]
    p = ds.save(tmp_path / "d.npz")
    assert main(["dataset", "info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "transitions: 20" in out and "episodes: 5" in out
    assert "source expert: 8 transitions, 2 episodes" in out
    assert main(["info", str(p)]) == 2  # `gpdp info` is for checkpoints: it said "folder not found" of the file
    assert capsys.readouterr().err.strip().splitlines() == [
        f"gpdp: error: {p} is a file, not a checkpoint folder; a dataset is described by gpdp dataset info {p}"]
    assert f"hash: {ds.content_hash()}" in out


def test_minari_round_trip(tmp_path):
    minari = pytest.importorskip("minari", reason="the optional 'minari' extra is not installed")
    import os

    ds = make_dataset(n_episodes=3, ep_len=4, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    ds.sources = np.repeat([0, 1, 1], 4).astype(np.int8)
    root = tmp_path / "minari"
    ds.to_minari("gpdp/test/round-trip-v0", root=root)
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        loaded = minari.load_dataset("gpdp/test/round-trip-v0")
        assert loaded.total_steps == len(ds) and loaded.total_episodes == 3
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    back = OfflineDataset.from_minari("gpdp/test/round-trip-v0", root=root)
    for k, v in ds.arrays().items():
        np.testing.assert_array_equal(back.arrays()[k], v, err_msg=k)
    assert back.metadata["env_id"] == "Walker2d-v5"
    with pytest.raises(DatasetError, match="already exists"):
        ds.to_minari("gpdp/test/round-trip-v0", root=root)


def test_minari_write_checks_the_id_first_and_leaves_nothing_half_written(tmp_path, monkeypatch, capsys):
    """Minari made the dataset's folder before it checked the id (an absolute path, here): `dataset convert` then
    ended in a ValueError traceback and left a folder that the next try called an existing dataset. A write that
    fails half-way (here after Minari wrote the episodes) leaves no folder either."""
    pytest.importorskip("minari", reason="the optional 'minari' extra is not installed")
    import minari.utils

    from gpdp.cli import main

    ds = make_dataset(n_episodes=3, ep_len=4, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    ds.save(tmp_path / "ds.npz")
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    for bad in (str(tmp_path / "ds-minari"), "no-version", "gpdp/two words-v0"):
        assert main(["dataset", "convert", str(tmp_path / "ds.npz"), f"minari:{bad}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"gpdp: error: {bad!r} is not a Minari dataset id: one of the form (namespace/)name-vN, "
                       "e.g. gpdp/walker2d-medium-expert-v0"], err
    assert not (tmp_path / "ds-minari").exists() and not any(root.rglob("*-v*"))

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(minari.utils, "MinariDataset", broken)  # after the episodes are on disk
    with pytest.raises(DatasetError, match="cannot write Minari dataset gpdp/test/broken-v0: disk full"):
        ds.to_minari("gpdp/test/broken-v0", root=root)
    assert not (root / "gpdp" / "test" / "broken-v0").exists()
    monkeypatch.undo()
    ds.to_minari("gpdp/test/broken-v0", root=root)  # the id is free again
    np.testing.assert_array_equal(OfflineDataset.from_minari("gpdp/test/broken-v0", root=root).actions, ds.actions)


def test_a_minari_dataset_not_on_this_machine_says_how_to_fetch_it(tmp_path, monkeypatch, capsys):
    pytest.importorskip("minari", reason="the optional 'minari' extra is not installed")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert main(["dataset", "info", "minari:gpdp/none-v0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gpdp: error: cannot load Minari dataset 'gpdp/none-v0': "), err
    assert "download=True" not in err[0] and "`minari download ID` fetches a published one" in err[0], err
