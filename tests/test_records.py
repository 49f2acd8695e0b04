"""Compact results records (gpdp.records): the JSON keeps every scalar, the rewards sit in a float32 traces file,
and everything that read the one-file form reads both."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gpdp import records
from gpdp.errors import GPDPError
from gpdp.records import phase_sums, read_record, same_record, write_record
from gpdp.report import recovery_split

REPO = Path(__file__).resolve().parents[1]
SHIFT = {"joints": [0], "first_step": 30, "num_steps": 20, "ignore_termination": True, "value": 0.0}


def _episode(rng, seed, length):
    r = rng.normal(1.0, 0.5, length)
    return {"seed": seed, "return": float(np.sum(r)), "length": length, "rewards": [float(x) for x in r]}


def _record(seed=0):
    """An old-form record: two algorithms, both conditions, episodes of different lengths (some fall early)."""
    rng = np.random.default_rng(seed)

    def cond(shifted):
        eps = [_episode(rng, 2203 + i, int(n)) for i, n in enumerate((100, 100, 42, 100, 35))]
        c = {"average": float(np.mean([e["return"] for e in eps])), "episodes": eps}
        return {**c, "shift": SHIFT} if shifted else c

    return {"kind": "gpdp-reproduce", "claims": [{"claim": "(1)", "holds": False}],
            "records": {a: [{"algorithm": a, "training_seed": 0,
                             "conditions": {"normal": cond(False), "shifted": cond(True)}}] for a in ("GPDP", "SAC-S")},
            "curves": []}


def test_round_trip_keeps_every_scalar_and_the_rewards_at_float32(tmp_path):
    old = _record()
    f = write_record(tmp_path / "results.json", old)
    doc = json.loads(f.read_text())
    assert "\"rewards\":" not in f.read_text()  # no trace inline
    traces = list(tmp_path.glob("results.rewards.*.npz"))
    assert [t.name for t in traces] == [doc["traces"]["file"]]
    back = read_record(f)
    assert "traces" not in back
    for algo, recs in old["records"].items():
        for c in ("normal", "shifted"):
            o, n = recs[0]["conditions"][c], back["records"][algo][0]["conditions"][c]
            assert n["average"] == o["average"] and "trace" not in n
            for eo, en in zip(o["episodes"], n["episodes"], strict=True):
                assert (en["seed"], en["return"], en["length"]) == (eo["seed"], eo["return"], eo["length"])
                np.testing.assert_array_equal(np.float32(en["rewards"]), np.float32(eo["rewards"]))
                assert ("phases" in en) == (c == "shifted")
    assert back["claims"] == old["claims"]


def test_phase_sums_are_the_float64_sums_of_the_rewards_as_evaluated(tmp_path):
    old = _record()
    f = write_record(tmp_path / "r.json", old)
    compact = read_record(f, traces=False)
    for algo in old["records"]:
        for eo, en in zip(old["records"][algo][0]["conditions"]["shifted"]["episodes"],
                          compact["records"][algo][0]["conditions"]["shifted"]["episodes"], strict=True):
            assert "rewards" not in en
            r = np.asarray(eo["rewards"])
            assert en["phases"]["before"] == float(np.sum(r[:30]))
            assert en["phases"]["after"] == float(np.sum(r[50:]))
        # the recovery table from the stored sums is the old record's, bit for bit
        assert recovery_split(compact["records"][algo]) == recovery_split(old["records"][algo])
        assert recovery_split(read_record(f)["records"][algo]) == recovery_split(old["records"][algo])


def test_another_window_needs_the_traces(tmp_path):
    from gpdp.envs import ActuatorFailureConfig

    f = write_record(tmp_path / "r.json", _record())
    other = ActuatorFailureConfig(joints=(0,), first_step=10, num_steps=5)
    with pytest.raises(GPDPError, match="read it with its reward traces"):
        recovery_split(read_record(f, traces=False)["records"]["GPDP"], other)
    got = recovery_split(read_record(f)["records"]["GPDP"], other)
    eps = _record()["records"]["GPDP"][0]["conditions"]["shifted"]["episodes"]
    assert got["before"] == pytest.approx(np.mean([np.sum(np.float32(e["rewards"][:10])) for e in eps]), rel=1e-6)


def test_same_rewards_same_bytes_and_one_traces_file(tmp_path):
    a = write_record(tmp_path / "a" / "r.json", _record())
    b = write_record(tmp_path / "b" / "r.json", _record())
    assert a.read_bytes() == b.read_bytes()
    (ta,), (tb,) = a.parent.glob("*.npz"), b.parent.glob("*.npz")
    assert ta.name == tb.name and ta.read_bytes() == tb.read_bytes()
    write_record(a, _record(seed=1))  # other rewards: a new traces file, the old one removed
    (tc,) = a.parent.glob("*.npz")
    assert tc.name != ta.name and json.loads(a.read_text())["traces"]["file"] == tc.name


def test_an_interrupted_write_leaves_the_old_pair_readable(tmp_path, monkeypatch):
    f = write_record(tmp_path / "r.json", _record())
    before = read_record(f)

    def fail(*a, **k):
        raise RuntimeError("stopped")

    monkeypatch.setattr(records, "atomic_write_json", fail)  # the new traces are written, then the JSON fails
    with pytest.raises(RuntimeError, match="stopped"):
        write_record(f, _record(seed=1))
    assert len(list(tmp_path.glob("*.npz"))) == 2  # the new traces sit beside the old pair, unnamed
    assert read_record(f) == before


def test_changed_or_missing_traces_are_clear_errors(tmp_path):
    f = write_record(tmp_path / "r.json", _record())
    (t,) = tmp_path.glob("*.npz")
    t.write_bytes(t.read_bytes()[:-10])
    with pytest.raises(GPDPError, match="does not match the sha256"):
        read_record(f)
    t.unlink()
    with pytest.raises(GPDPError, match="which is not beside it"):
        read_record(f)
    assert read_record(f, traces=False)["records"]["GPDP"][0]["conditions"]["normal"]["average"]


def test_old_form_is_read_as_it_is_and_compares_equal_to_its_compact_form(tmp_path):
    old = _record()
    (tmp_path / "old.json").write_text(json.dumps(old, indent=2))
    assert read_record(tmp_path / "old.json") == old
    assert records.has_traces_inline(tmp_path / "old.json")  # what tests/test_repository.py refuses
    keys = ("kind", "claims", "records", "curves")
    assert same_record(tmp_path / "old.json", old, keys)
    f = write_record(tmp_path / "new.json", old)
    assert same_record(f, old, keys)
    assert not records.has_traces_inline(f)
    changed = _record()
    changed["records"]["GPDP"][0]["conditions"]["shifted"]["episodes"][2]["rewards"][5] += 1e-3
    assert not same_record(f, changed, keys) and not same_record(tmp_path / "old.json", changed, keys)
    # a difference below float32's resolution is no difference in what is stored
    tiny = _record()
    tiny["records"]["GPDP"][0]["conditions"]["normal"]["episodes"][0]["rewards"][0] *= 1 + 1e-12
    assert same_record(f, tiny, keys)


def test_length_that_disagrees_with_the_rewards_is_refused(tmp_path):
    bad = _record()
    bad["records"]["GPDP"][0]["conditions"]["normal"]["episodes"][1]["length"] = 7
    with pytest.raises(GPDPError, match="length 7 but 100 rewards"):
        write_record(tmp_path / "r.json", bad)
    assert not list(tmp_path.iterdir())


def test_phase_rule_matches_recovery_split():
    r = np.r_[np.full(30, 1.0), np.zeros(20), np.full(50, 0.5)]
    assert phase_sums(r, 30, 50)["walks_again"]  # half the rate afterwards
    assert not phase_sums(np.r_[np.full(30, 1.0), np.zeros(20), np.full(50, 0.49)], 30, 50)["walks_again"]
    assert not phase_sums(r[:50], 30, 50)["walks_again"]  # fell inside the window


def test_conversion_script_converts_checks_and_skips_converted(tmp_path):
    (tmp_path / "task").mkdir()
    old = _record()
    (tmp_path / "task" / "results.json").write_text(json.dumps(old, indent=2))
    (tmp_path / "task" / "other.json").write_text('{"a": 1}')
    run = [sys.executable, str(REPO / "experiments" / "compact_records.py"), str(tmp_path)]
    out = subprocess.run(run, capture_output=True, text=True, check=True).stdout
    assert "1 record(s)" in out and (tmp_path / "task" / "other.json").read_text() == '{"a": 1}'
    assert read_record(tmp_path / "task" / "results.json")["records"]["SAC-S"][0]["conditions"]["normal"][
        "average"] == old["records"]["SAC-S"][0]["conditions"]["normal"]["average"]
    again = subprocess.run(run, capture_output=True, text=True, check=True).stdout
    assert "0 record(s)" in again


CONVERTED = REPO / "results" / "walker2d-v5-recipes" / "ours-sac0"


@pytest.mark.skipif(not (CONVERTED / "results.json").exists(), reason="no committed record")
def test_a_committed_compact_record_gives_its_committed_table(tmp_path, monkeypatch):
    """The committed table.md of a converted folder, made again from its compact results.json: every line the
    same but the one that says when and by which commit the statistics were computed."""
    import gpdp.reproduce

    sys.path.insert(0, str(REPO / "experiments"))
    import intervals

    if "traces" not in json.loads((CONVERTED / "results.json").read_text()):
        pytest.skip("this record is not converted")
    for name in ("results.json", "table.md", json.loads((CONVERTED / "results.json").read_text())["traces"]["file"]):
        shutil.copy(CONVERTED / name, tmp_path / name)
    monkeypatch.setattr(gpdp.reproduce, "_same_results", lambda *a: False)  # write it again, not keep it
    intervals.rewrite_table(tmp_path)
    old, new = ((p / "table.md").read_text().splitlines() for p in (CONVERTED, tmp_path))
    assert len(old) == len(new)
    differ = [(a, b) for a, b in zip(old, new, strict=True) if a != b]
    assert len(differ) == 1 and differ[0][0].startswith("Machine:"), differ


def test_a_record_read_back_and_written_again_is_the_same_bytes(tmp_path):
    """What experiments/intervals.py --rewrite does: the phase sums stay those of the float64 rewards as evaluated,
    not of their float32 copy, so nothing in git changes."""
    f = write_record(tmp_path / "r.json", _record())
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    back = read_record(f)
    assert same_record(f, back, ("kind", "claims", "records", "curves"))
    write_record(f, back)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
