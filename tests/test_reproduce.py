"""``experiments.reproduce``: an entry end to end on a tiny budget, its files and columns, and its reruns.

The end-to-end test trains Fig. 1f's TSR (through an EKF, known Q) on a
5-step cart-pole with ``tests.configs.TINY``'s settings, 2 seeds and 2
outer steps, in this process, then kills the run after its first outer step
by hand (the rows and checkpoint of the second removed) and reruns the same
command: it resumes to the same metrics.csv, and a third run trains and
changes nothing; with the run folders deleted (a fresh checkout), a fourth
keeps the run from the committed results folder. One method only, since
each costs a compilation (about 10 s here); the summary's columns with
several methods and the five-panel
figure are checked on made-up curves.
"""

import csv
import json
import math
import os
import shutil

import numpy as np
import pytest

from embrl_jax.cli import runs
from experiments import reproduce
from tests.configs import TINY, changed_settings
from tests.snapshots import snapshot


def tiny_settings() -> list[str]:
    """``--set FIELD=VALUE`` pairs that turn the default TrainConfig into TINY (method and outer steps left out)."""
    return [part for s, value in changed_settings(TINY) for part in ("--set", f"{'.'.join(s.path)}={value}")]


def _read(path) -> str:
    with open(path) as f:
        return f.read()


def _summary(path) -> list[dict]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == reproduce.SUMMARY_COLUMNS
        return list(reader)


def _check_results(panel, root):
    assert sorted(os.listdir(panel)) == ["figure.png", "metrics", "setup.json", "summary.csv"]
    assert os.listdir(panel / "metrics") == ["tsr.csv"]
    assert _read(panel / "metrics" / "tsr.csv") == _read(root / "tsr" / "metrics.csv")
    (row,) = _summary(panel / "summary.csv")
    assert (row["entry"], row["task"], row["method"], row["seeds"], row["outer_steps"], row["env_steps"]) == (
        "fig1f", "occluded_cartpole", "tsr", "2", "2", "20",
    )  # fmt: skip
    metrics = runs.read_metrics(str(root / "tsr" / "metrics.csv"))
    finals = [float(m["eval_return"]) for m in metrics if m["outer_step"] == "2"]
    got = [float(row[c]) for c in ("final_mean", "final_ci95", "final_min", "final_max")]
    np.testing.assert_allclose(got, [*reproduce.interval(finals), min(finals), max(finals)], rtol=1e-5)
    assert row["normalized"] == "1" and row["normalized_low"] == "" and float(row["random_return"]) != 0
    assert float(row["wall_s"]) > 0 and "cpu" in row["machine"]
    assert f"numpy {np.__version__}" in row["machine"]  # the versions that move rounding are recorded
    from matplotlib import image

    assert image.imread(str(panel / "figure.png")).ndim == 3


@pytest.mark.slow
def test_fig1f_writes_its_results_and_resumes(tmp_path, capsys, monkeypatch):
    out, root = tmp_path / "results", tmp_path / "runs"
    argv = ["fig1f", "--methods", "tsr", "--seeds", "2", "--outer-steps", "2", "--env-arg", "horizon=5",
            *tiny_settings(), "--out", str(out), "--runs", str(root)]  # fmt: skip
    assert reproduce.main(argv) == 0
    runs_root = root / "fig1f"
    _check_results(out / "fig1f", runs_root)
    config = runs.read_run(str(runs_root / "tsr")).config
    assert (config.execution_filter, config.em.known_noise, config.em.hidden) == ("ekf", True, (8, 8))
    setup = json.loads(_read(out / "fig1f" / "setup.json"))
    assert setup["setup"]["method_settings"]["tsr"] == ["execution_filter=ekf", "em.known_noise=true"]
    assert setup["setup"]["method_settings"]["or"] == [] and "em.hidden=8,8" in setup["setup"]["settings"]
    assert len(setup["commands"]) == 1

    # Kill the run after its first outer step: the rows and checkpoint of step 2 gone, the session left open.
    whole = _read(runs_root / "tsr" / "metrics.csv")
    with open(runs_root / "tsr" / "metrics.csv", "w") as f:
        f.write("".join(whole.splitlines(keepends=True)[:3]))  # the header and step 1's two seeds
    shutil.rmtree(runs_root / "tsr" / "checkpoints" / "step_2")
    sessions = json.loads(_read(runs_root / "tsr" / reproduce.SESSIONS))
    sessions["sessions"][-1]["seconds"] = None
    runs.write_json(str(runs_root / "tsr" / reproduce.SESSIONS), sessions)
    capsys.readouterr()
    assert reproduce.main(argv) == 0
    assert "fig1f tsr: resumed" in capsys.readouterr().out
    assert _read(runs_root / "tsr" / "metrics.csv") == whole
    killed, resumed = json.loads(_read(runs_root / "tsr" / reproduce.SESSIONS))["sessions"]
    assert killed["killed"] and killed["seconds"] >= 0 and (resumed["from_step"], resumed["to_step"]) == (1, 2)
    _check_results(out / "fig1f", runs_root)

    # Finished: kept, nothing trained or rewritten in the run folders, and setup.json still names the commit
    # that trained the run, not the one that rewrote the results.
    trained = [s["commit"] for s in json.loads(_read(runs_root / "tsr" / reproduce.SESSIONS))["sessions"]]
    before = snapshot(root)
    monkeypatch.setattr(reproduce, "commit", lambda: "later")
    assert reproduce.main(argv) == 0
    assert "fig1f tsr: kept" in capsys.readouterr().out
    assert snapshot(root) == before
    setup = json.loads(_read(out / "fig1f" / "setup.json"))
    assert len(setup["commands"]) == 1
    assert setup["trained_at"] == {"tsr": list(dict.fromkeys(c or "unknown" for c in trained))}
    assert "later" not in json.dumps(setup)

    # Other settings for the same run folder are refused before anything is written.
    with pytest.raises(SystemExit, match="holds a run with other settings"):
        reproduce.main([*argv, "--seeds", "3"])
    assert snapshot(root) == before

    # A fresh checkout has the committed results but no run folders: the method is kept from the results
    # folder, not trained again, and the folder keeps its numbers and commits.
    results = snapshot(out / "fig1f" / "metrics"), _read(out / "fig1f" / "summary.csv")
    shutil.rmtree(root)
    capsys.readouterr()
    assert reproduce.main(argv) == 0
    assert "fig1f tsr: kept from" in capsys.readouterr().out
    assert not (root / "fig1f" / "tsr").exists()
    assert (snapshot(out / "fig1f" / "metrics"), _read(out / "fig1f" / "summary.csv")) == results
    assert json.loads(_read(out / "fig1f" / "setup.json"))["trained_at"] == setup["trained_at"]
    # Under another setup the committed run does not count: it trains again.
    assert reproduce.committed_runs(str(out), "fig1f", reproduce.PANELS["fig1f"], {"seeds": 3}, 2, {"tsr": 2}) == {}


@pytest.mark.parametrize(
    "name, method", [("fig1f", "tsr"), ("fig1f", "ek-embrl-1"), ("fig1f", "or"), ("fig1a", "dreamerv3")]
)
def test_train_flags_give_the_config_asked_for(name, method):
    """What ``embrl train`` makes of the flags reproduce passes is the config it compares run folders with."""
    from embrl_jax.cli import command, plans

    overrides = reproduce.parse_settings(["em.hidden=8,8", "ppo.num_updates=5", "dreamer.deter=8", "batch_size=4"])
    config = reproduce.method_config(reproduce.PANELS[name], method, overrides, 3)
    argv = ["train", "--env", reproduce.PANELS[name].task, "--method", method, *reproduce._train_flags(config)]
    assert plans.resolve_fresh(command._parser().parse_args(argv))[0].config == config
    assert (config.num_outer_steps, config.dreamer.deter, config.em.hidden) == (3, 8, (8, 8))


def _finished(method, finals, steps=(100.0, 200.0)):
    from embrl_jax.cli.plots import Curve

    returns = np.stack([np.zeros(len(finals)), np.asarray(finals, np.float64)], axis=1)
    return reproduce.Finished(method, "", Curve(method, "pendulum", np.asarray(steps), returns), 12.5, "cpu")


def test_setup_names_the_commits_that_trained_the_runs():
    done = [_finished("tsr", [1.0])._replace(commits=("abc", "def")), _finished("or", [1.0])._replace(commits=("abc",))]
    assert reproduce.trained_at(done) == {"commit": "abc; def", "trained_at": {"tsr": ["abc", "def"], "or": ["abc"]}}
    assert reproduce.trained_at([]) == {"commit": None, "trained_at": {}}


def test_summary_rows_normalize_by_tsr():
    panel = reproduce.PANELS["fig1a"]
    done = [_finished("tsr", [80.0, 90.0, 100.0]), _finished("or", [20.0, 30.0, 40.0, 50.0])]
    tsr, observed = reproduce.summary_rows("fig1a", panel, done, 10.0)
    assert (tsr["normalized"], tsr["normalized_low"]) == (1.0, "")
    assert (observed["seeds"], observed["outer_steps"], observed["env_steps"]) == (4, 2, 200)
    assert (observed["final_median"], observed["final_min"], observed["final_max"]) == (35.0, 20.0, 50.0)
    score, low, high = reproduce.normalized_score([20.0, 30.0, 40.0, 50.0], [80.0, 90.0, 100.0], 10.0)
    assert (observed["normalized"], observed["normalized_low"], observed["normalized_high"]) == (score, low, high)
    assert math.isclose(score, 25.0 / 80.0) and low < score < high
    (alone,) = reproduce.summary_rows("fig1a", panel, done[1:], 10.0)
    assert alone["normalized"] == "" and alone["wall_s"] == 12.5
    below = reproduce.summary_rows("fig1a", panel, done, 95.0)  # TSR's mean 90 is below this "random" return
    assert [r["normalized"] for r in below] == ["", ""]


def test_fieller_interval_brackets_the_score_and_opens_without_a_margin():
    rng = np.random.default_rng(0)
    method, tsr = rng.normal(50.0, 5.0, 5), rng.normal(90.0, 5.0, 5)
    score, low, high = reproduce.normalized_score(method, tsr, 10.0)
    assert low < score < high and math.isclose(score, (method.mean() - 10.0) / (tsr.mean() - 10.0))
    _, low, high = reproduce.normalized_score(method, rng.normal(10.0, 5.0, 5), 10.0)  # TSR no better than random
    assert math.isnan(low) and math.isnan(high)


def test_five_panels_share_one_legend(tmp_path):
    from matplotlib import image

    from embrl_jax.cli.plots import Curve

    panels = []
    for i, name in enumerate(reproduce.FIGURES["fig1"]):
        panel = reproduce.PANELS[name]
        curves = [Curve(m, panel.task, np.arange(1, 4) * 100.0, np.arange(6.0).reshape(2, 3) + j) for j, m in
                  enumerate(panel.methods)]
        done = [reproduce.Finished(c.label, "", c, 1.0, "") for c in curves]
        panels.append((panel, done, -1.0 - i))
    reproduce.plot_panels(panels, str(tmp_path / "fig.png"))
    pixels = image.imread(str(tmp_path / "fig.png"))
    assert pixels.shape[1] > 4 * pixels.shape[0]  # five panels in a row
    assert "ek-embrl" not in reproduce.PANELS["fig1d"].methods
    shown = {m for name in reproduce.FIGURES["fig1"] for m in reproduce.PANELS[name].methods}
    assert shown == set(reproduce.COLORS) - {"ek-embrl-1", "ek-embrl-2", "po-1", "po-2"}

