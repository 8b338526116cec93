"""Offline learning from a fixed dataset (Table 3's protocol): pink noise, ``make_offline``, the experiment scripts.

The learner test and the scripts' end-to-end tests share one tiny
configuration on landmark_nav (``experiments.table3``'s ``--tiny`` at T = 10,
6 trajectories), so the scripts' TSR program is the one the learner test
compiled (the session's persistent compilation cache).
"""

import argparse
import csv
import dataclasses
import json
import os

import jax
import numpy as np
import pytest

import envs
from embrl_jax.offline import collect_dataset, make_offline, pink_noise
from envs.landmark_nav import LandmarkNav
from experiments import ablation, commit, table3

HORIZON, TRAJECTORIES = 10, 6
SHRUNK = ["--datasets", "1", "--runs", "2", "--trajectories", str(TRAJECTORIES), "--horizon", str(HORIZON),
          "--model-steps", "2", "--ppo-updates", "2", "--tiny"]  # fmt: skip


@pytest.mark.parametrize("exponent", [0.0, 1.0, 2.0])
def test_pink_noise_has_unit_variance_and_the_spectral_slope(exponent):
    # 256 draws of T = 512: the averaged periodogram, fitted by least squares in log-log over 0 < f < 1/2.
    num_steps = 512
    x = np.asarray(jax.vmap(lambda k: pink_noise(k, num_steps, 2, exponent))(jax.random.split(jax.random.key(0), 256)))
    assert x.shape == (256, num_steps, 2)
    # Each entry is N(0, 1): the variance over draws, averaged over time and columns.
    np.testing.assert_allclose(x.var(axis=0).mean(), 1.0, atol=0.05)
    power = (np.abs(np.fft.rfft(x, axis=1)) ** 2).mean(axis=(0, 2))
    freqs = np.fft.rfftfreq(num_steps)
    inside = slice(1, num_steps // 2)
    slope = np.polyfit(np.log(freqs[inside]), np.log(power[inside]), 1)[0]
    # The averaged power at each frequency has a relative error of 1/sqrt(512) (256 draws x 2 columns);
    # over 255 frequencies spread over 2.4 decades the slope's error is about 0.01.
    assert abs(slope + exponent) < 0.05, slope


def test_pink_noise_is_reproducible_and_checks_its_arguments():
    np.testing.assert_array_equal(pink_noise(jax.random.key(3), 9, 1), pink_noise(jax.random.key(3), 9, 1))
    with pytest.raises(ValueError, match="num_steps"):
        pink_noise(jax.random.key(0), 1, 1)


@dataclasses.dataclass(frozen=True)
class _NoSimulator(LandmarkNav):
    """landmark_nav whose simulator refuses to run: a learner given it can only use the dataset."""

    def init(self, key):
        raise AssertionError("offline learning sampled an initial state")

    def transition(self, key, state, action):
        raise AssertionError("offline learning stepped the true system")

    def observe(self, key, state):
        raise AssertionError("offline learning observed the true system")


@pytest.fixture(scope="module")
def landmark():
    env = envs.make("landmark_nav", horizon=HORIZON)
    data = jax.jit(lambda k: collect_dataset(k, env, TRAJECTORIES, table3.BASE_ACTION, table3.NOISE_COV))
    return env, data


def _flags(*argv: str) -> argparse.Namespace:
    """The flags ``table3`` and ``ablation`` share, parsed from ``argv``."""
    parser = argparse.ArgumentParser()
    table3.add_arguments(parser)
    return parser.parse_args(list(argv))


TINY_BUDGET = ("--tiny", "--model-steps", "2", "--ppo-updates", "2")


def _tiny(method: str):
    return table3.config(_flags(*TINY_BUDGET), method)


def test_offline_learner_jits_vmaps_and_uses_only_the_dataset(landmark):
    env, collect = landmark
    data, other = collect(jax.random.key(0)), collect(jax.random.key(1))
    config = _tiny("tsr")
    # The learner's task refuses to simulate: tracing would raise if learning touched anything but the dataset.
    blind = dataclasses.replace(_NoSimulator(), horizon=HORIZON)
    learn = jax.jit(jax.vmap(make_offline(env, config, learn_env=blind), in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(2), 2)
    state, metrics = learn(keys, data)
    _, again = learn(keys, other)
    assert learn._cache_size() == 1
    assert metrics.returns.shape == (2, config.eval_episodes)
    assert metrics.elbo.shape == metrics.smoothed_fraction.shape == (2, config.model_steps)
    assert np.all(np.isfinite(np.asarray(metrics.returns))) and np.all(np.isfinite(np.asarray(metrics.model_error)))
    # Runs differ by key, and the model is learned from the dataset it is given.
    assert not np.allclose(metrics.returns[0], metrics.returns[1])
    assert not np.allclose(metrics.model_error, again.model_error)
    assert jax.tree.leaves(state.model)[0].shape[0] == 2


def _text(path):
    with open(path) as f:
        return f.read()


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _check_outputs(out, columns_of_runs, names, trials):
    runs = _rows(os.path.join(out, "runs.csv"))
    assert tuple(runs[0]) == columns_of_runs
    assert sorted({r["method"] for r in runs}) == sorted(names) and len(runs) == len(names) * trials
    assert all(np.isfinite(float(r["return"])) and float(r["wall"]) >= 0 for r in runs)
    summary = _rows(os.path.join(out, "summary.csv"))
    assert tuple(summary[0]) == table3.SUMMARY_COLUMNS
    assert [s["method"] for s in summary] == list(names) + ["random"]
    assert all(int(s["n"]) == trials for s in summary[:-1]) and int(summary[-1]["n"]) == table3.RANDOM_EPISODES
    assert os.path.getsize(os.path.join(out, "table.md")) > 0
    assert tuple(_rows(os.path.join(out, "steps.csv"))[0]) == table3.STEP_COLUMNS
    with open(os.path.join(out, "setup.json")) as f:
        assert set(json.load(f)["configs"]) == set(names)
    return runs, summary


@pytest.mark.slow
def test_table3_script_writes_its_files_and_resumes(tmp_path, landmark, monkeypatch):
    out = str(tmp_path / "table3")
    table3.main(SHRUNK + ["--methods", "tsr", "--out", out])
    runs, summary = _check_outputs(out, table3.RUN_COLUMNS, ["tsr"], 2)
    # 1 for TSR itself, or empty where its mean is not above random's (as it may be at this budget).
    assert summary[0]["normalized"] in ("1.0", "nan")
    before = _text(os.path.join(out, "runs.csv"))
    # A rerun (after a kill, say) skips the finished blocks; on another machine, with
    # nothing left to train, it does not list that machine as one that ran rows.
    monkeypatch.setattr(table3, "machine", lambda: "another machine")
    table3.main(SHRUNK + ["--methods", "tsr", "--out", out])
    assert _text(os.path.join(out, "runs.csv")) == before
    # Each row names the code that ran it; a resumed run lists its command once.
    assert {r["commit"] for r in runs} == {commit() or "unknown"}
    assert {r["selected_step"] for r in runs} == {"2"}  # without --holdout the model of the last of 2 steps
    with open(os.path.join(out, "setup.json")) as f:
        record = json.load(f)
    assert len(record["commands"]) == 1 and record["machines"] == [record["machine"]] != ["another machine"]
    with pytest.raises(SystemExit, match="another --out"):
        table3.main(SHRUNK + ["--methods", "tsr", "--out", out, "--prealign"])


def test_the_smoothed_fraction_is_averaged_over_the_steps_that_choose():
    config = lambda **em: table3.config(_flags("--tiny", "--model-steps", "20", "--ppo-updates", "20"), "p-embrl", **em)
    assert table3.choice_steps(config()) == 10  # the training default chooses in the first 10 steps
    assert table3.choice_steps(config(gate_smoothing_steps=None)) == 20
    assert table3.choice_steps(config(gate_smoothing=False)) == 20  # always smoothed: the fraction is 1
    assert table3.choice_steps(_tiny("tsr")) == 0


def test_holdout_enters_the_setup_only_when_asked():
    assert "holdout" not in table3._setup(_flags(*TINY_BUDGET), 2)  # the records made before it keep their setup
    assert table3._setup(_flags(*TINY_BUDGET, "--holdout", "10"), 2)["holdout"] == 10


def test_set_changes_every_methods_config_and_needs_an_out():
    changed = _flags(*TINY_BUDGET, "--set", "em.weight_decay=3", "--set", "batch_size=4", "--out", "elsewhere")
    for method in table3.METHODS:
        default = _tiny(method)
        want = dataclasses.replace(default, batch_size=4, em=dataclasses.replace(default.em, weight_decay=3.0))
        assert table3.config(changed, method) == want
    arm = table3.config(changed, "p-embrl", **ablation.ARMS["smooth"][1])  # an ablation arm's change on top
    assert arm.em.weight_decay == 3.0 and arm.em.gate_smoothing is False
    with pytest.raises(SystemExit, match="pass an --out"):
        table3.config(_flags(*TINY_BUDGET, "--set", "em.weight_decay=3"), "tsr")
    refused = [("model_steps=4", "fixed by the protocol; use --model-steps"), ("ppo.num_updates=4", "use --ppo-updates"),
               ("policy_updates=model_step", "fixed by the protocol"), ("em.estimator=ekf", "expected FIELD=VALUE"),
               ("em.weight_decay=-1", "EMConfig.weight_decay must be >= 0")]  # fmt: skip
    for pair, message in refused:
        with pytest.raises(SystemExit, match=message):
            table3.config(_flags(*TINY_BUDGET, "--set", pair, "--out", "elsewhere"), "tsr")


def test_seeds_are_trials_split_over_the_datasets():
    flags = lambda seeds: argparse.Namespace(seeds=seeds, datasets=5, runs=5)
    assert table3.trials(flags(None)) == (5, 5) and table3.trials(flags(30)) == (5, 6)
    with pytest.raises(SystemExit, match="multiple of --datasets"):
        table3.trials(flags(7))


@pytest.mark.slow
def test_ablation_script_reports_the_smoothed_fraction(tmp_path):
    # One P-EMBRL arm: each arm compiles its own program (about 40 s here).
    out = str(tmp_path / "ablation")
    ablation.main(SHRUNK + ["--arms", "gated", "--out", out])
    runs, summary = _check_outputs(out, table3.RUN_COLUMNS, ["gated"], 2)
    steps = _rows(os.path.join(out, "steps.csv"))
    assert len(steps) == 2 * 2
    # A step's fraction is of the batch's trajectories (averaged over its EM iterations); the arm
    # gates at every step, so a run's fraction is the mean of its two steps', the summary's their mean.
    fractions = {(int(r["run"]), int(r["step"])): float(r["smoothed_fraction"]) for r in steps}
    assert all(0.0 <= f <= 1.0 for f in fractions.values())
    per_run = [np.mean([fractions[(run, step)] for step in range(2)]) for run in range(2)]
    np.testing.assert_allclose([float(r["smoothed_fraction"]) for r in runs], per_run, rtol=1e-6)
    np.testing.assert_allclose(float(summary[0]["smoothed_fraction"]), np.mean(per_run), rtol=1e-6)
    table = _text(os.path.join(out, "fraction.md"))
    assert "| model-learning step | gated |" in table and "| 2 |" in table


def test_the_fraction_table_keeps_every_arm_in_the_file(tmp_path):
    # A run of one arm (``--arms gated``) rewrites fraction.md from steps.csv, which
    # also holds an earlier run's ``smooth`` rows: both columns stay, TSR has none.
    path = tmp_path / "steps.csv"
    rows = [(arm, run, step, value) for arm, value in (("smooth", 1.0), ("gated", 0.5), ("tsr", 1.0))
            for run in range(2) for step in range(3)]  # fmt: skip
    path.write_text("dataset,run,method,step,smoothed_fraction\n"
                    + "".join(f"0,{run},{arm},{step},{value}\n" for arm, run, step, value in rows))
    table = ablation.fraction_table(str(path), every=2)
    assert table.splitlines()[0] == "| model-learning step | smooth | gated |"
    assert table.splitlines()[2:] == ["| 1 | 1.000 ± 0.000 | 0.500 ± 0.000 |", "| 3 | 1.000 ± 0.000 | 0.500 ± 0.000 |"]


def test_a_config_field_added_since_a_run_at_its_default_resumes_it():
    """A folder's configs are reprs of the version that ran them: a new field at its default matches them."""
    from embrl_jax.train import TrainConfig

    config = TrainConfig(method="p-embrl")
    earlier = repr(config).replace("action_bound_coef=0.0, ", "")  # the repr before PPOConfig had the field
    assert earlier != repr(config)
    assert table3.config_text(config, earlier) == earlier
    assert table3.config_text(config, repr(config)) == repr(config)
    for changed in (dataclasses.replace(config, ppo=dataclasses.replace(config.ppo, action_bound_coef=1.0)),
                    dataclasses.replace(config, batch_size=8)):  # fmt: skip
        assert table3.config_text(changed, earlier) != earlier


def test_the_diagnostic_filters_scale_the_learned_noise_and_nothing_else():
    from embrl_jax import em, models
    from experiments.offline_filter import _scaled_noise

    dynamics = em.em_init(jax.random.key(0), envs.make("pendulum"), em.EMConfig(hidden=(4,))).dynamics
    raw = jax.random.normal(jax.random.key(1), dynamics.chol_raw.shape)  # a full lower part, unequal diagonal
    dynamics = dynamics.replace(chol_raw=raw)
    scaled = _scaled_noise(dynamics, 10.0)
    np.testing.assert_allclose(models.noise_cov(scaled), 10.0 * models.noise_cov(dynamics), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(scaled.net), jax.tree.leaves(dynamics.net)):
        np.testing.assert_array_equal(a, b)
