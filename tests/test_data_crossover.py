"""experiments/data_crossover.py: the mix holds exactly one dataset's expert episodes and the other's medium
episodes, records both parents, is made once and checked on the next call, and bad input is refused with a
clear message; the driver refuses task folders without a dataset or a GPDP run."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import data_crossover  # noqa: E402

from gpdp.collect import EXPERT, MEDIUM  # noqa: E402
from gpdp.data import OfflineDataset  # noqa: E402
from gpdp.errors import GPDPError  # noqa: E402

META = {"env_id": "Walker2d-v5", "obs_dim": 3, "action_dim": 2, "action_low": [-1, -1], "action_high": [1, 1],
        "source_names": ["expert", "medium"]}


def dataset(tag: float, sources=(EXPERT, EXPERT, MEDIUM, MEDIUM, MEDIUM), length=7, meta=None) -> OfflineDataset:
    """Episodes whose observations name the dataset (tag) and the episode (its index)."""
    parts = []
    for i, s in enumerate(sources):
        obs = np.full((length, 3), tag, np.float32)
        obs[:, 1] = i
        trunc = np.zeros(length, bool)
        trunc[-1] = True
        parts.append({"observations": obs, "actions": np.zeros((length, 2), np.float32),
                      "rewards": np.full(length, tag + i, np.float32), "next_observations": obs,
                      "terminations": np.zeros(length, bool), "truncations": trunc,
                      "sources": np.full(length, s, np.int8)})
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return OfflineDataset.from_arrays(arrays, dict(meta or META))


def test_the_mix_is_one_datasets_expert_half_and_the_others_medium_half():
    a, b = dataset(1.0), dataset(2.0, sources=(EXPERT, MEDIUM, MEDIUM))
    mix = data_crossover.crossover(a, b)
    src = mix.episode_sources()
    assert list(src) == [EXPERT, EXPERT, MEDIUM, MEDIUM]
    first = mix.observations[mix.episode_starts]
    assert first[:, 0].tolist() == [1.0, 1.0, 2.0, 2.0]      # a's expert episodes, then b's medium ones
    assert first[:, 1].tolist() == [0, 1, 1, 2]              # whole episodes, in their order
    assert len(mix) == 4 * 7 and mix.episode_lengths().tolist() == [7] * 4
    assert mix.metadata["expert_half_from"] == a.content_hash()
    assert mix.metadata["medium_half_from"] == b.content_hash()
    assert mix.metadata["env_id"] == "Walker2d-v5" and "content_hash" not in mix.metadata
    # the converse mix is another dataset
    assert data_crossover.crossover(b, a).content_hash() != mix.content_hash()


def test_datasets_that_cannot_be_mixed_are_refused():
    a = dataset(1.0)
    with pytest.raises(GPDPError, match="differ in env_id"):
        data_crossover.crossover(a, dataset(2.0, meta=META | {"env_id": "Hopper-v5"}))
    with pytest.raises(GPDPError, match="no medium episodes"):
        data_crossover.crossover(a, dataset(2.0, sources=(EXPERT,)))
    no_sources = OfflineDataset.from_arrays({k: v for k, v in a.arrays().items() if k != "sources"}, META)
    with pytest.raises(GPDPError, match="no `sources`"):
        data_crossover.crossover(no_sources, a)


def test_the_mix_is_made_once_and_checked_against_its_record(tmp_path):
    pa, pb = dataset(1.0).save(tmp_path / "a.npz"), dataset(2.0).save(tmp_path / "b.npz")
    out = tmp_path / "mix" / "dataset.npz"
    info = data_crossover.make_mix(out, pa, pb)
    assert info["expert_episodes"] == 2 and info["medium_episodes"] == 3 and info["transitions"] == 35
    assert info["hash"] == OfflineDataset.load(out).content_hash()
    assert json.loads((out.parent / "dataset.json").read_text()) == info
    stamp = out.stat().st_mtime_ns
    assert data_crossover.make_mix(out, pa, pb) == info and out.stat().st_mtime_ns == stamp  # not made again
    rec = json.loads((out.parent / "dataset.json").read_text())
    (out.parent / "dataset.json").write_text(json.dumps(rec | {"hash": "0" * 64}))
    with pytest.raises(GPDPError, match="is not the mix"):
        data_crossover.make_mix(out, pa, pb)


def test_a_run_trained_on_another_dataset_is_refused(tmp_path):
    run = tmp_path / "run"
    assert not data_crossover.trained(run, "ab" * 32)
    run.mkdir()
    (run / "agent.json").write_text(json.dumps({"dataset_hash": "ab" * 32, "trained_steps": 50_000}))
    assert not data_crossover.trained(run, "ab" * 32)                 # half-way: resume it
    (run / "agent.json").write_text(json.dumps({"dataset_hash": "ab" * 32, "trained_steps": 100_000}))
    assert data_crossover.trained(run, "ab" * 32)
    with pytest.raises(GPDPError, match="not on the mix"):
        data_crossover.trained(run, "cd" * 32)


def test_the_driver_needs_task_folders_with_a_dataset_and_a_run(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    assert data_crossover.main(["--a", str(tmp_path / "a"), "--b", str(tmp_path / "b"),
                                "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("data_crossover: error: ") and "dataset.npz not found" in err
    assert not (tmp_path / "out").exists()
    assert data_crossover.main(["--episodes", "0"]) == 2
