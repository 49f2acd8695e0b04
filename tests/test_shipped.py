"""The trained agents shipped with the package: specs, provenance, and the `shipped` reproduce preset."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import gymnasium
import jax
import mujoco
import numpy as np
import pytest

from gpdp.checkpoint import load_params, params_hash
from gpdp.cli import main
from gpdp.policies import load_policy, resolve_agent_path, shipped_agent_dir
from gpdp.reproduce import PRESETS, preset_from_args, reproduce
from gpdp.rows import POLICY_ROWS

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("kind,folder", [("gpdp", "gpdp"), ("diffusion", "gpdp"), ("dql", "dql"),
                                         ("sac-d", "sac"), ("sac-s", "sac")])
def test_shipped_specs_name_the_package_folders(kind, folder):
    path = resolve_agent_path(kind, "Walker2d-v5")
    assert path == shipped_agent_dir("Walker2d-v5", kind)
    assert path.parent.name == "Walker2d-v5" and path.name == folder


def _shipped(kind: str) -> list[str]:
    from gpdp.policies import shipped_env_ids

    return [env for env in shipped_env_ids(kind) if "@" not in env]


@pytest.mark.parametrize("kind,env_id", [(k, e) for k in ("gpdp", "dql") for e in _shipped(k)])
def test_shipped_record_matches_the_shipped_parameters_and_the_committed_run(kind, env_id):
    """shipped.json must describe the files beside it, for every task with a shipped agent: same parameter
    hash as the agent file, and the same evaluation numbers as the committed record it names (a stale copy
    fails here)."""
    d = shipped_agent_dir(env_id, kind)
    rec = json.loads((d / "shipped.json").read_text())
    params, meta = load_params(d, "agent", kind=kind)
    assert rec["params_hash"] == params_hash(params) == meta["params_hash"]
    assert rec["updates"] == meta["trained_steps"] and rec["dataset_hash"] == meta["dataset_hash"]
    where = rec["evaluation_record"]
    results = json.loads((REPO / where["results"]).read_text())
    (committed,) = [r for r in results["records"][where["algorithm"]] if r["training_seed"] == where["training_seed"]]
    for c in ("normal", "shifted"):
        assert rec["evaluation"][c]["average"] == committed["conditions"][c]["average"]
    run_header = json.loads((REPO / rec["source_run"] / "agent.json").read_text())
    assert run_header["params_hash"] == rec["params_hash"]


def _shipped_pairs() -> list[tuple[str, str]]:
    return [(k, e) for k in ("sac-s", "sac-d", "gpdp", "diffusion", "dql") for e in _shipped(k)]


@pytest.mark.parametrize("kind,env_id", _shipped_pairs())
def test_every_shipped_agent_loads_and_acts_in_its_task(kind, env_id):
    """Every task's shipped agents: the spec resolves to the package folder, the header names the task, and the
    policy gives an action inside the task's bounds."""
    from gpdp.envs import env_spec
    from gpdp.policies import trained_env_id

    assert resolve_agent_path(kind, env_id) == shipped_agent_dir(env_id, kind)
    assert trained_env_id(f"{kind}:{env_id}") == env_id
    es = env_spec(env_id)
    obs, _ = gymnasium.make(env_id).reset(seed=0)
    action = np.asarray(load_policy(f"{kind}:{env_id}", env_id).act(obs[None]))
    assert action.shape == (1, es.action_dim)
    assert np.all(action >= es.action_low - 1e-6) and np.all(action <= es.action_high + 1e-6)


@pytest.mark.parametrize("env_id", [e for e in _shipped("gpdp") if e != "Walker2d-v5"])
def test_evaluate_a_shipped_agent_of_another_task_from_any_folder(env_id, tmp_path, monkeypatch, capsys):
    """`gpdp evaluate --policy gpdp:TASK --condition both` from a folder that is not the repository: the
    agent comes from the installed package, the failure is the task's default (Walker2d's is the shipped
    preset's test above)."""
    from gpdp.envs import default_failed_joints

    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--policy", f"gpdp:{env_id}", "--condition", "both", "--episodes", "1", "--seed",
                 "0", "--out", "eval.json", "--quiet"]) == 0
    rec = json.loads((tmp_path / "eval.json").read_text())
    assert rec["env_id"] == env_id and set(rec["conditions"]) == {"normal", "shifted"}
    assert rec["conditions"]["shifted"]["shift"]["joints"] == list(default_failed_joints(env_id))


def test_info_names_the_shipped_agents_provenance(capsys):
    assert main(["info", "gpdp:Walker2d-v5"]) == 0
    out = capsys.readouterr().out
    assert "shipped as: gpdp:Walker2d-v5" in out and "300000 updates" in out
    assert "dataset: hash 177a3c3a" in out and "trained by: gpdp reproduce --preset hours" in out
    assert "signal variance 4 (fixed at 4)" in out and "exact GP on 1000 states of the 1 best" in out


def test_unknown_shipped_agent_is_one_clear_error(capsys):
    """A task nothing is shipped for (Ant-v5): one error line naming every task that has a shipped GPDP."""
    assert main(["evaluate", "--policy", "gpdp:Ant-v5", "--env", "Ant-v5", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gpdp: error:") and "gpdp:Walker2d-v5" in err[0]
    assert all(f"gpdp:{env}" in err[0] for env in _shipped("gpdp"))


@pytest.mark.parametrize("env_id", ["Ant-v5", "NoSuchTask-v0"])
def test_reproduce_of_a_task_without_shipped_agents_is_one_error_naming_those_with(env_id, tmp_path, capsys):
    """A task with no shipped agents (Ant-v5 runs end to end, but nothing is shipped for it) and an id that is
    no task at all: one `gpdp: error:` line that names every task the shipped preset can evaluate."""
    have = [e for e in _shipped("gpdp") if e in _shipped("dql") and e in _shipped("sac-d")]
    assert "Walker2d-v5" in have
    assert main(["reproduce", "--env", env_id, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"gpdp: error: no sac-d / gpdp / dql agent is shipped for {env_id}")
    assert f"(the shipped preset exists for: {', '.join(have)})" in err[0]
    assert not (tmp_path / "out").exists()


def test_shipped_preset_rejects_training_options():
    with pytest.raises(Exception, match="--seeds is for the training presets"):
        preset_from_args("shipped", (0, 1))


def test_shipped_diffusion_is_the_gpdp_networks_without_guidance():
    g = load_policy("gpdp:Walker2d-v5", "Walker2d-v5")
    u = load_policy("diffusion:Walker2d-v5", "Walker2d-v5")
    assert g.guided and not u.guided and g.guidance_summary["signal_variance"] == 4.0
    assert params_hash(g.params) == params_hash(u.params)


# Where the committed evaluations of the shipped Walker2d agents were made, and so where they repeat bit for bit:
# results/walker2d-v5-shipped-avx2 on an AMD EPYC with AVX2 only, results/walker2d-v5-shipped-avx512 on an AMD
# EPYC with AVX-512 and results/walker2d-v5-shipped-amd-25-17-avx512 on another one, family 25 model 17, whose
# evaluations differ from the first AVX-512 one's (all float32), with requirements/lock.txt (MuJoCo 4.0.1, JAX
# 0.10.2). The first two were made before records named the CPU's family and model (`cpu_id`), so they match
# by model name and route only, and only where no record names this CPU's id. The agents' shipped.json records
# were made on a 2-core Intel Xeon with AMX-BF16 before the row rule of gpdp.rows, when an episode depended on
# the number of episodes beside it: no evaluation at this commit repeats them, on any CPU, and the test says so
# in its skip reason until an AMX Xeon makes a new one.
CPU_RECORDS = (REPO / "results/walker2d-v5-shipped-avx2/results.json",
               REPO / "results/walker2d-v5-shipped-avx512/results.json",
               REPO / "results/walker2d-v5-shipped-amd-25-17-avx512/results.json")


def same_cpu_records(records: list[dict], route: str, model: str, cpu: str, versions: tuple) -> list[dict]:
    """The records made on this CPU with these versions: those naming this CPU id, else those made before records
    named one (`cpu_id`) on the same model name and route, never a record naming another id."""
    same = [r for r in records if (r["machine"]["instruction_set"], r["machine"]["cpu_model"]) == (route, model)
            and (r["versions"]["jax"], r["versions"]["mujoco"], r["versions"]["gymnasium"]) == versions]
    exact = [r for r in same if r["machine"].get("cpu_id") and r["machine"]["cpu_id"] == cpu]
    return exact or [r for r in same if not r["machine"].get("cpu_id")]


def test_a_record_naming_this_cpu_id_wins_and_one_naming_another_never_matches():
    def rec(cpu_id=None, route="AVX-512, float32"):
        m = {"instruction_set": route, "cpu_model": "AMD EPYC", **({"cpu_id": cpu_id} if cpu_id else {})}
        return {"machine": m, "versions": {"jax": "j", "mujoco": "m", "gymnasium": "g"}}

    old, genoa, other, avx2 = rec(), rec("AMD family 25 model 17"), rec("AMD family 26 model 2"), rec(route="AVX2")
    v = ("j", "m", "g")
    assert same_cpu_records([old, genoa, other, avx2], "AVX-512, float32", "AMD EPYC", "AMD family 25 model 17",
                            v) == [genoa]
    assert same_cpu_records([old, genoa, avx2], "AVX-512, float32", "AMD EPYC", "AMD family 25 model 1", v) == [old]
    assert same_cpu_records([genoa], "AVX-512, float32", "AMD EPYC", "AMD family 26 model 2", v) == []
    assert same_cpu_records([old], "AVX-512, float32", "AMD EPYC", "", ("j2", "m", "g")) == []


def _committed_numbers() -> tuple[dict | None, str]:
    """{algorithm: {condition: average}} committed for this CPU route and these versions, or None and why not."""
    from gpdp.checkpoint import cpu_id, cpu_model, instruction_set_path

    route = instruction_set_path()
    here = (jax.__version__, mujoco.__version__, gymnasium.__version__)
    if route.startswith("AMX"):
        v = json.loads((REPO / "results/walker2d-v5-hours/results.json").read_text())["versions"]
        if (v["jax"], v["mujoco"], v["gymnasium"]) != here:
            return None, f"the AMX record was made with JAX/MuJoCo/Gymnasium {v['jax']}/{v['mujoco']}/{v['gymnasium']}"
        out = {}
        for kind, algo in (("gpdp", "GPDP"), ("dql", "D-QL")):
            rec = json.loads((shipped_agent_dir("Walker2d-v5", kind) / "shipped.json").read_text())
            if rec["evaluation"]["normal"].get("policy_rows") != POLICY_ROWS:
                return None, ("the AMX record (shipped.json) was evaluated before the row rule of gpdp.rows; "
                              "no AMX record of this commit's evaluation is committed")
            out[algo] = {c: rec["evaluation"][c]["average"] for c in ("normal", "shifted")}
        return out, ""
    records = [(f, json.loads(f.read_text())) for f in CPU_RECORDS]
    for f, rec in records:
        if any(r[0]["conditions"]["normal"].get("policy_rows") != POLICY_ROWS for r in rec["records"].values()):
            return None, f"{f} was evaluated before the row rule of gpdp.rows"
    model = cpu_model()  # "AVX-512, float32" is also an Intel without AMX: other kernels
    same = same_cpu_records([rec for _, rec in records], route, model, cpu_id(), here)
    if not same:
        routes = ", ".join(f"{rec['machine']['cpu_model']} {rec['machine'].get('cpu_id', '')} "
                           f"({rec['machine']['instruction_set']})" for _, rec in records)
        return None, (f"no committed record for this CPU ({model} {cpu_id()}, {route}) with JAX/MuJoCo/Gymnasium "
                      f"{'/'.join(here)} "
                      f"(records: {routes}; install with -c requirements/lock.txt on one of those CPUs)")
    rec = same[0]
    return {a: {c: recs[0]["conditions"][c]["average"] for c in ("normal", "shifted")}
            for a, recs in rec["records"].items()}, ""


@pytest.mark.slow
def test_shipped_preset_reproduces_the_committed_numbers(tmp_path):
    """The default preset evaluates the shipped agents with the protocol: all five rows, both conditions, and
    (evaluation being a pure function of agent and seed) the committed run's averages on the same software."""
    preset = replace(PRESETS["shipped"], gif_steps=12)
    res = reproduce(preset, tmp_path / "out", progress=False, log=lambda *a: None)
    out = tmp_path / "out"
    results = json.loads((out / "results.json").read_text())
    assert set(results["records"]) == {"SAC-S", "SAC-D", "GPDP", "Diffusion (no guidance)", "D-QL"}
    table = (out / "table.md").read_text()
    assert "Walker2d reproduction (shipped)" in table and "not trained here" in table
    assert "training seed 0 of `results/walker2d-v5-hours/runs/gpdp-seed0`" in table
    assert ("the behaviour agent (SAC-S / SAC-D and the dataset's source): SAC recipe `ours` (alpha tuned "
            "automatically, every training episode from its own start state; SAC seed 0, 1000000 steps)") in table
    assert results["behaviour_recipe"].startswith("SAC recipe `ours`")
    assert (out / "fig_returns.png").exists() and (out / "fig_shifted_rewards.png").exists()
    assert (out / "gpdp-shifted.gif").exists() or "no GIF" in table
    assert len(res["claims"]) == 3
    committed, why = _committed_numbers()
    if committed is not None:  # the committed numbers repeat exactly on the CPU route and versions that made them
        for algo, conds in committed.items():
            for c, average in conds.items():
                got = results["records"][algo][0]["conditions"][c]["average"]
                assert got == pytest.approx(average, rel=1e-9), (algo, c)
    # a second call reuses every evaluation and refuses another plan in the same folder
    reproduce(preset, out, progress=False, log=lambda *a: None)
    with pytest.raises(Exception, match="another plan"):
        reproduce(replace(preset, episodes=3), out, progress=False, log=lambda *a: None)


def test_the_committed_numbers_are_checked_where_they_were_made():
    """Says, as a skip with its reason, when this machine cannot check the committed numbers exactly (another CPU
    route or other versions), instead of passing without checking."""
    committed, why = _committed_numbers()
    if committed is None:
        pytest.skip(why)
    assert set(committed) >= {"GPDP", "D-QL"}


def _other_shipped_tasks() -> list[str]:
    return [e for e in _shipped("gpdp") if e != "Walker2d-v5" and e in _shipped("dql") and e in _shipped("sac-d")]


@pytest.mark.parametrize("env_id", _other_shipped_tasks())
def test_shipped_preset_of_another_task_writes_its_table(env_id, tmp_path):
    """`gpdp reproduce --env TASK` evaluates that task's shipped agents with the task's own failure, writes its
    table and GIF (one episode per condition, to keep it short: episode 0 of the 10-episode run, gpdp.rows; the
    Walker2d test above checks the numbers)."""
    from gpdp.envs import default_failed_joints

    preset = replace(PRESETS["shipped"], episodes=1, gif_steps=12)
    out = tmp_path / "out"
    res = reproduce(preset, out, env_id=env_id, progress=False, log=lambda *a: None)
    results = json.loads((out / "results.json").read_text())
    assert results["env_id"] == env_id and len(res["claims"]) == 3
    assert set(results["records"]) == {"SAC-S", "SAC-D", "GPDP", "Diffusion (no guidance)", "D-QL"}
    table = (out / "table.md").read_text()
    assert f"{env_id.split('-v')[0]} reproduction (shipped)" in table and "not trained here" in table
    assert (out / "gpdp-shifted.gif").exists()
    assert results["records"]["GPDP"][0]["conditions"]["shifted"]["shift"]["joints"] == list(
        default_failed_joints(env_id))


def test_the_authors_recipe_sac_is_shipped_beside_ours_as_env_at_recipe():
    """sac-d:Walker2d-v5@authors is the SAC trained as the authors' code trains (fixed alpha 0.2, every
    training episode reset with seed 2203); ours stays sac-d:Walker2d-v5."""
    from gpdp.policies import shipped_env_ids

    path = resolve_agent_path("sac-d", "Walker2d-v5@authors")
    assert path.name == "sac-authors" and path.parent.name == "Walker2d-v5"
    assert resolve_agent_path("sac-s", "Walker2d-v5@authors") == path
    assert "Walker2d-v5@authors" in shipped_env_ids("sac-d") and "Walker2d-v5" in shipped_env_ids("sac-d")
    cfg = json.loads((path / "policy.json").read_text())["config"]
    assert cfg["alpha"] == 0.2 and cfg["reset_seeds"] == "authors" and cfg["warmup_steps"] == 10_000
    assert cfg["total_steps"] == 1_000_000
    ours = json.loads((shipped_agent_dir("Walker2d-v5", "sac-d") / "policy.json").read_text())["config"]
    assert ours.get("alpha") is None and ours.get("reset_seeds", "protocol") == "protocol"
    policy = load_policy("sac-d:Walker2d-v5@authors", "Walker2d-v5")
    assert policy.act(gymnasium.make("Walker2d-v5").reset(seed=2203)[0][None]).shape == (1, 6)
