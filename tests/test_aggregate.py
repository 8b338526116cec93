"""``experiments.aggregate``: IQM and probability of improvement against direct computations, failure modes, files."""

import csv
import json
import math
import os

import numpy as np
import pytest
from scipy import stats

from experiments import aggregate


def test_iqm_and_its_interval_match_a_trimmed_mean():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(12, 3))
    iqm, low, high = aggregate.iqm_interval(scores, reps=300)
    # rliable's IQM: the mean of the middle 50% of all runs of all tasks.
    np.testing.assert_allclose(iqm, stats.trim_mean(scores.reshape(-1), 0.25), rtol=1e-12)
    assert low < iqm < high
    assert high - low < 1.5  # a bootstrap interval of 36 unit-variance values, not a degenerate one


def test_probability_of_improvement_counts_pairs():
    x = np.array([[1.0], [2.0], [3.0], [4.0]])
    y = np.array([[0.5], [2.0], [3.5]])
    # pairs (x_i, y_j): x > y counts 1, ties 1/2
    direct = np.mean([[1.0 if a > b else 0.5 if a == b else 0.0 for b in y[:, 0]] for a in x[:, 0]])
    p, low, high = aggregate.improvement_interval(x, y, reps=300)
    np.testing.assert_allclose(p, direct, rtol=1e-12)
    assert 0.0 <= low <= p <= high <= 1.0


@pytest.mark.parametrize(
    "ppo, trace, reference, mode",
    [
        (0.9, dict(model_error_min=0.001, model_error_last=0.01, estimation_error=0.01), 0.01, "model-degrades"),
        (0.1, dict(model_error_min=0.001, model_error_last=0.002, estimation_error=0.01), 0.01, "ppo-stall"),
        (0.9, dict(model_error_min=0.001, model_error_last=0.001, estimation_error=0.2), 0.01, "filter-diverges"),
        (0.9, dict(model_error_min=math.nan, model_error_last=math.nan, estimation_error=math.nan), 0.01,
         "model-misleads"),
    ],
)
def test_failure_modes(ppo, trace, reference, mode):
    assert aggregate.failure_mode(ppo, trace, reference) == mode


def _write_panel(root, panel, random, finals, method_traces=None):
    folder = os.path.join(root, panel, "metrics")
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(root, panel, "setup.json"), "w") as f:
        json.dump({"setup": {"random_return": {"value": random}}}, f)
    columns = ["method", "seed", "outer_step", "eval_return", "model_error", "estimation_error", "ppo_return"]
    for method, values in finals.items():
        with open(os.path.join(folder, f"{method}.csv"), "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(columns)
            for seed, value in enumerate(values):
                for step in (1, 2, 3):
                    # the last two evaluations average to the final value
                    ret = value + (0.5 if step == 3 else -0.5 if step == 2 else -50.0)
                    writer.writerow([method, seed, step, ret, 0.001, 0.01, value])


def test_files_count_failures_and_follow_failed_seeds(tmp_path):
    record, results, out = tmp_path / "record", tmp_path / "results", tmp_path / "out"
    # Random 0, TSR's median 10: P-EMBRL's seed 1 (score 2) fails in the record and scores 9 now.
    _write_panel(record, "fig1a", 0.0, {"tsr": [9.0, 10.0, 11.0], "p-embrl": [10.0, 2.0, 12.0]})
    _write_panel(results, "fig1a", 0.0, {"tsr": [9.0, 10.0, 11.0, 10.0], "p-embrl": [10.0, 9.0, 12.0, 4.0]})
    assert aggregate.main(["--results", str(results), "--record", str(record), "--out", str(out), "--reps", "50"]) == 0
    with open(out / "fig1.csv", newline="") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert rows["p-embrl"]["failed"] == "1" and rows["tsr"]["failed"] == "0"
    assert rows["p-embrl"]["seeds"] == "4"
    np.testing.assert_allclose(float(rows["p-embrl"]["normalized_mean"]), np.mean([10, 9, 12, 4]) / 10, rtol=1e-3)
    failed = (out / "failed_runs.md").read_text()
    line = next(s for s in failed.splitlines() if "| p-embrl | 1 |" in s)
    assert "2.0 (0.20)" in line and "ppo-stall" in line and "9.0 (0.90)" in line
    assert "| tsr |" not in failed
    assert "| fig1a (pendulum) | p-embrl | 4 |" in (out / "summary.md").read_text()
