import hashlib
import io
import json
import time
import zipfile

import numpy as np
import pytest

from gpdp.agents.action_log import LEGACY, PARTIAL, ActionLog, chunk_file, npz_bytes, read_chunked
from gpdp.errors import CheckpointError, GPDPError


def _actions(n, dim=3, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, dim)).astype(np.float32)


def _log(out, actions, chunk_steps=4, capacity=100):
    log = ActionLog(out, actions.shape[1], capacity, chunk_steps)
    log.actions[:len(actions)] = actions
    return log


def _stats(path):
    st = path.stat()
    return st.st_ino, st.st_mtime_ns


def test_chunks_round_trip_and_full_chunks_are_written_once(tmp_path):
    acts = _actions(14)
    log = _log(tmp_path, acts)
    entry = log.save(10)
    assert entry["chunk_steps"] == 4 and entry["steps"] == 10
    assert [c["file"] for c in entry["chunks"]] == ["actions/chunk-000000.npz", "actions/chunk-000001.npz"]
    assert entry["partial"]["file"] == PARTIAL and entry["partial"]["steps"] == 2
    for item in [*entry["chunks"], entry["partial"]]:  # the digests are the files' own (sha256sum's)
        assert hashlib.sha256((tmp_path / item["file"]).read_bytes()).hexdigest() == item["sha256"]
    with np.load(tmp_path / chunk_file(1)) as z:  # plain .npz files
        np.testing.assert_array_equal(z["actions"], acts[4:8])
    with np.load(tmp_path / PARTIAL) as z:
        np.testing.assert_array_equal(z["actions"], acts[8:10])

    back = ActionLog(tmp_path, 3, 100, chunk_steps=50)  # a run keeps the chunk size loop.json names
    assert back.load({"action_log": json.loads(json.dumps(entry))}, 10)
    np.testing.assert_array_equal(back.actions[:10], acts[:10])
    assert back.chunk_steps == 4
    before = [_stats(tmp_path / chunk_file(i)) for i in range(2)]
    back.actions[10:14] = acts[10:14]
    entry2 = back.save(13)
    assert [c["file"] for c in entry2["chunks"]][2:] == ["actions/chunk-000002.npz"]
    assert entry2["chunks"][:2] == entry["chunks"]
    assert [_stats(tmp_path / chunk_file(i)) for i in range(2)] == before  # not rewritten
    np.testing.assert_array_equal(read_chunked(tmp_path, entry2, 13, 3), acts[:13])
    entry3 = back.save(16)
    assert len(entry3["chunks"]) == 4 and entry3["partial"]["steps"] == 0  # a multiple: an empty partial chunk
    np.testing.assert_array_equal(read_chunked(tmp_path, entry3, 16, 3), back.actions[:16])


def test_the_same_actions_give_the_same_bytes_whatever_the_clock(monkeypatch):
    acts = _actions(50)
    first = npz_bytes(acts)
    monkeypatch.setattr(time, "time", lambda: 1.9e9)
    monkeypatch.setattr(time, "localtime", lambda *a: time.struct_time((2030, 3, 17, 12, 0, 0, 0, 76, 0)))
    assert npz_bytes(acts.copy()) == first
    assert npz_bytes(acts[:-1]) != first
    entries = zipfile.ZipFile(io.BytesIO(first)).infolist()
    assert [(e.filename, e.date_time) for e in entries] == [("actions.npy", (1980, 1, 1, 0, 0, 0))]


def test_a_changed_or_missing_chunk_is_an_error_naming_it(tmp_path):
    acts = _actions(10)
    entry = _log(tmp_path, acts).save(10)
    meta = {"action_log": entry}
    chunk = tmp_path / chunk_file(1)
    good = chunk.read_bytes()
    other = acts[4:8].copy()
    other[0, 0] = -other[0, 0]
    chunk.write_bytes(npz_bytes(other))  # a valid file with other actions
    with pytest.raises(CheckpointError, match=r"chunk-000001\.npz differs from the one checkpointed"):
        ActionLog(tmp_path, 3, 100, 4).load(meta, 10)
    chunk.write_bytes(good)
    (tmp_path / PARTIAL).write_bytes(b"truncated")
    with pytest.raises(CheckpointError, match=r"partial\.npz differs"):
        ActionLog(tmp_path, 3, 100, 4).load(meta, 10)
    (tmp_path / PARTIAL).unlink()
    with pytest.raises(CheckpointError, match=r"action log file .*partial\.npz is missing"):
        ActionLog(tmp_path, 3, 100, 4).load(meta, 10)
    chunk.unlink()
    with pytest.raises(CheckpointError, match=r"action log file .*chunk-000001\.npz is missing"):
        ActionLog(tmp_path, 3, 100, 4).load(meta, 10)
    with pytest.raises(CheckpointError, match="does not hold the checkpoint's 11 steps"):
        ActionLog(tmp_path, 3, 100, 4).load(meta, 11)
    with pytest.raises(CheckpointError, match="action_log entry is incomplete"):
        ActionLog(tmp_path, 3, 100, 4).load({"action_log": {"chunk_steps": 4}}, 10)
    with pytest.raises(GPDPError, match="chunk size must be 1 step or more"):
        ActionLog(tmp_path, 3, 100, 0)


def test_an_older_single_file_log_is_read_and_replaced_by_chunks(tmp_path):
    acts = _actions(10)
    np.savez_compressed(tmp_path / LEGACY, actions=acts)
    log = ActionLog(tmp_path, 3, 5, 4)  # a capacity below the checkpoint's steps grows
    assert log.load({"step": 10}, 10)
    np.testing.assert_array_equal(log.actions[:10], acts)
    with pytest.raises(CheckpointError, match="holds .* but the checkpoint at step 12 has 12 steps"):
        ActionLog(tmp_path, 3, 20, 4).load({}, 12)
    entry = log.save(10)
    assert (tmp_path / LEGACY).exists()  # kept until loop.json names the chunks (the caller removes it then)
    log.remove_legacy()
    assert not (tmp_path / LEGACY).exists()
    np.testing.assert_array_equal(read_chunked(tmp_path, entry, 10, 3), acts)
    assert not ActionLog(tmp_path, 3, 20, 4).load({}, 10)  # no log named and no actions.npz: none
    log.complete = False  # the first actions unknown: nothing is written, loop.json gets no entry
    assert log.save(12) is None
