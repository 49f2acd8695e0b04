"""experiments/gp_swap.py: the crossed guidance files (one fit's targets, the other's hyper-parameters, a span of
the dataset's actions) and the 2 x 2 table, from small made-up fits and evaluations checked by hand."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import gp_swap  # noqa: E402
from test_gp_targets import gpdp, task  # noqa: E402

from gpdp.agents.gpdp import Guidance  # noqa: E402

X = np.arange(12, dtype=np.float64).reshape(6, 2) / 10.0


def fit(path: Path, y: float, noise: float, lengthscale: float, x: np.ndarray = X) -> Path:
    """A guidance file as the GPDP run saves an exact GP: targets all `y`, the given hyper-parameters."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, x=x, y=np.full((len(x), 1), y), episodes=np.asarray(1), noise_variance=np.asarray(noise),
             signal_variance=np.asarray(4.0), lengthscale=np.asarray(lengthscale), state_mean=np.zeros(2),
             state_std=np.ones(2), episode_index=np.asarray(0), episode_return=np.asarray(1.0),
             targets=np.frombuffer(b"altered" if y > 0 else b"dataset", np.uint8), fit_seconds=np.asarray(0.1),
             signal_variance_source=np.frombuffer(b"fit", np.uint8), standardized=np.asarray(False),
             candidate_variance=np.frombuffer(b"beta", np.uint8))
    return path


def test_a_crossed_file_has_one_fits_targets_and_the_others_hyperparameters(tmp_path):
    alt, data = fit(tmp_path / "a.npz", 0.5, 0.1, 7.0), fit(tmp_path / "d.npz", -0.5, 0.2, 8.0)
    arrays = gp_swap.crossed_guidance(alt, data)
    assert np.all(arrays["y"] == 0.5) and arrays["targets"].tobytes() == b"altered"
    assert float(arrays["noise_variance"]) == 0.2 and float(arrays["lengthscale"]) == 8.0
    out = tmp_path / "crossed.npz"
    np.savez(out, **arrays)
    g = Guidance.load(out)  # the policy's own loader refactorises the GP with the swapped hyper-parameters
    assert g.gp.hyper.noise_variance == pytest.approx(0.2) and np.allclose(np.asarray(g.gp.y), 0.5)


def test_a_spliced_file_takes_the_dataset_actions_in_its_span_only(tmp_path):
    alt, data = fit(tmp_path / "a.npz", 0.5, 0.1, 7.0), fit(tmp_path / "d.npz", -0.5, 0.2, 8.0)
    early = gp_swap.crossed_guidance(alt, alt, data, (0, 2))
    assert early["y"][:, 0].tolist() == [-0.5, -0.5, 0.5, 0.5, 0.5, 0.5]
    assert float(early["noise_variance"]) == 0.1  # the altered fit's hyper-parameters
    late = gp_swap.crossed_guidance(alt, alt, data, (2, None))
    assert late["y"][:, 0].tolist() == [0.5, 0.5, -0.5, -0.5, -0.5, -0.5]


def test_fits_on_other_states_are_refused(tmp_path):
    alt, other = fit(tmp_path / "a.npz", 0.5, 0.1, 7.0), fit(tmp_path / "o.npz", -0.5, 0.2, 8.0, x=X + 1.0)
    with pytest.raises(gp_swap.GPDPError, match="different states"):
        gp_swap.crossed_guidance(alt, other)


def test_the_table_pairs_every_cell_with_the_run_as_trained(tmp_path, monkeypatch):
    import gp_targets

    monkeypatch.setattr(gp_targets, "HORIZON", 10)
    folder = task(tmp_path, "alpha-0.2-sac2")  # as trained: 300 normal (2 falls), 200 shifted; refit: 400, 250
    fit(folder / "runs/gpdp-seed0/guidance.npz", 0.5, 0.1, 7.0)
    fit(folder / "gp-targets-dataset/run/guidance.npz", -0.5, 0.2, 8.0)
    names = [*gp_swap.CROSSED, *gp_swap.REFIT]
    for k, name in enumerate(names):  # cell k: 1 fall, every shifted episode 10 * (k + 1) above the run as trained
        rec = {"kind": "gpdp-evaluation", "machine": {"cpu_model": "CPU", "instruction_set": "ISA"},
               "versions": {"mujoco": "4.0.1"},
               "conditions": gpdp([400.0, 400.0, 100.0], [100.0 + 10 * (k + 1), 200.0 + 10 * (k + 1),
                                                          300.0 + 10 * (k + 1)], normal_lengths=[10, 10, 3])}
        (folder / "gp-swap" / name).mkdir(parents=True)
        (folder / "gp-swap" / name / "evaluation.json").write_text(json.dumps(rec))
    for name in gp_swap.REFIT:  # a refit's hyper-parameters are its own fit's
        fit(folder / "gp-swap" / name / "run" / "guidance.npz", 0.3, 0.05, 6.0)
    s = gp_swap.summarise("alpha-0.2-sac2", folder)
    cells = {r["cell"]: r for r in s["rows"]}
    assert list(cells) == ["as-trained", *names, "dataset-refit"]
    assert cells["as-trained"]["normal_falls"] == 2 and cells["dataset-refit"]["normal_falls"] == 0
    r = cells["altered-targets-dataset-fit"]
    assert r["normal_falls"] == 1 and r["normal"] == pytest.approx(300.0)
    assert r["shifted_difference"]["mean"] == pytest.approx(10.0)
    assert r["hyperparameter_values"]["noise_variance"] == pytest.approx(0.2)
    assert cells[f"dataset-actions-from-{gp_swap.SPLIT}"]["shifted_difference"]["mean"] == pytest.approx(40.0)
    m1 = cells["one-sample-targets"]
    assert m1["hyperparameters"] == "own fit" and m1["hyperparameter_values"]["noise_variance"] == pytest.approx(0.05)
    assert m1["shifted_difference"]["mean"] == pytest.approx(50.0)
    table = gp_swap.markdown(s, "python experiments/gp_swap.py")
    assert f"| altered, dataset at steps 0-{gp_swap.SPLIT - 1} | altered (0.100, 7.00) |" in table
    assert "| dataset | dataset (0.200, 8.00) | 400.0 | 0 | 0.40 | 250.0 " in table  # 0 of 3 against 2: 6 / 15
    assert "| altered, M = 1 | own fit (0.050, 6.00) | 300.0 | 1 | 1.00 | 250.0 " in table
    assert "SAC-S 180.0, SAC-D 240.0, D-QL 210.0" in table


def test_fishers_exact_test_by_hand():
    # 2 of 2 against 0 of 2: the tables with 0, 1, 2 events in the first row have probabilities 1/6, 4/6, 1/6
    assert gp_swap.fisher_exact(2, 0, 2) == pytest.approx(1 / 3)
    assert gp_swap.fisher_exact(1, 1, 2) == pytest.approx(1.0)
    assert gp_swap.fisher_exact(0, 0, 30) == 1.0
    # 3 of 3 against 0 of 3: 2 * 1 / C(6, 3)
    assert gp_swap.fisher_exact(3, 0, 3) == pytest.approx(2 / 20)


def test_a_missing_evaluation_is_a_clear_error(tmp_path):
    folder = task(tmp_path, "alpha-0.2-sac2")
    fit(folder / "runs/gpdp-seed0/guidance.npz", 0.5, 0.1, 7.0)
    fit(folder / "gp-targets-dataset/run/guidance.npz", -0.5, 0.2, 8.0)
    with pytest.raises(gp_swap.GPDPError, match="does not exist"):
        gp_swap.summarise("alpha-0.2-sac2", folder)
