"""``results/README.md`` and the README's score table are what the committed data give."""

import csv
import math
import os
import shutil

import numpy as np
import pytest

from experiments import results_readme

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "results")


def test_committed_files_are_generated():
    """Fails when a summary changed without ``python -m experiments.results_readme``."""
    with open(os.path.join(RESULTS, "README.md")) as f:
        assert f.read() == results_readme.results_markdown(RESULTS)
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    assert readme == results_readme.readme_with_scores(readme, results_readme.score_table(RESULTS))


def _panel(path, finals):
    """A Fig. 1-style folder with one method whose seeds end at ``finals``."""
    os.makedirs(os.path.join(path, "metrics"))
    with open(os.path.join(path, "metrics", "tsr.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "seed", "outer_step", "eval_return"])
        for seed, value in enumerate(finals):
            w.writerows([["tsr", seed, 1, -1000.0], ["tsr", seed, 2, value]])
    columns = results_readme.__dict__.get("SUMMARY_COLUMNS") or [
        "entry", "task", "method", "seeds", "final_mean", "final_ci95", "final_median", "final_min",
        "final_max", "normalized", "normalized_low", "normalized_high", "wall_s", "machine",
    ]  # fmt: skip
    with open(os.path.join(path, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        w.writerow({
            "entry": "fig1a", "task": "pendulum", "method": "tsr", "seeds": len(finals),
            "final_mean": np.mean(finals), "final_ci95": 1.0, "final_median": np.median(finals),
            "final_min": min(finals), "final_max": max(finals), "normalized": 1.0, "normalized_low": "",
            "normalized_high": "", "wall_s": 12.0, "machine": "a test machine",
        })  # fmt: skip


def test_iqm_is_the_mean_of_the_middle_half_of_the_last_evaluations(tmp_path):
    finals = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 1000.0]  # the middle half: 20, 30, 40, 50
    _panel(tmp_path / "fig1a", finals)
    assert results_readme.panel_finals(str(tmp_path / "fig1a"), "tsr") == finals
    text = results_readme.results_markdown(str(tmp_path))
    row = next(line for line in text.splitlines() if line.startswith("| TSR |"))
    assert row.split(" | ")[3] == "35.00"
    assert "a test machine" in text


def test_a_changed_summary_makes_the_committed_file_stale(tmp_path, capsys):
    copy = tmp_path / "results"
    shutil.copytree(RESULTS, copy)
    readme = tmp_path / "README.md"
    shutil.copy(os.path.join(ROOT, "README.md"), readme)
    argv = ["--results", str(copy), "--readme", str(readme)]
    assert results_readme.main(argv + ["--check"]) == 0
    summary = next(
        os.path.join(root, "summary.csv") for root, _, files in sorted(os.walk(copy)) if "summary.csv" in files
    )
    with open(summary, newline="") as f:
        rows = list(csv.DictReader(f))
    key = "final_mean" if "final_mean" in rows[0] else "mean"
    rows[0][key] = str(float(rows[0][key]) + 1.0)
    with open(summary, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    assert results_readme.main(argv + ["--check"]) == 1
    assert "out of date" in capsys.readouterr().err
    assert results_readme.main(argv) == 0  # regenerates
    assert results_readme.main(argv + ["--check"]) == 0


def test_dirty_commits_are_marked(tmp_path):
    folder = tmp_path / "table3"
    folder.mkdir()
    with open(folder / "summary.csv", "w") as f:
        f.write("method,n,mean,ci95,median,min,max,normalized,smoothed_fraction,wall\n")
        f.write("tsr,2,1.0,0.5,1.0,0.5,1.5,1.0,nan,10.0\n")
    with open(folder / "runs.csv", "w") as f:
        f.write("dataset,run,method,return,commit\n0,0,tsr,0.5,abc1234-dirty\n0,1,tsr,1.5,def5678\n")
    text = results_readme.results_markdown(str(tmp_path))
    assert "`abc1234`†" in text and "`def5678`" in text and "abc1234-dirty" not in text


def test_score_table_needs_its_markers():
    with pytest.raises(ValueError, match="scores:start"):
        results_readme.readme_with_scores("no block here", "| a |\n")
    assert math.isnan(results_readme._iqm([]))
