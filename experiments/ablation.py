"""§VII-D ablation: P-EMBRL that always smooths against ELBO-gated smoothing, on Table 3's landmark setting.

    python -m experiments.ablation [--arms smooth,gated,tsr] [--datasets 5] [--runs 5] [--seeds N]
        [--model-steps 50] [--ppo-updates 200] [--set FIELD=VALUE]... [--out results/ablation]

The datasets, runs, budget and evaluation are ``experiments.table3``'s (the
same flags, the same keys, so dataset ``d`` is Table 3's dataset ``d``); the
arms are variants of P-EMBRL with data association (the raw detections,
maximum-likelihood association in every particle filter update):

- ``smooth``: every M-step on the backward-simulation smoother's
  trajectories (``EMConfig.gate_smoothing=False``);
- ``gated``: per trajectory, the filter's (ancestor-traced) or the
  smoother's trajectories, whichever has the higher ELBO (§V-C), at every
  model-learning step (``gate_smoothing_steps=None``), so that the choice is
  made over the whole run;
- ``gated-10``: the training default, the choice made in the first 10
  model-learning steps only and the smoother used after (this is Table 3's
  P-EMBRL row; not run unless named);
- ``tsr``: the normalization's reference (regression on the true states).

Both P-EMBRL arms use the Markov-chain particle entropy (``EMConfig``'s
default ``entropy_estimator="markov"``), the ELBO estimate that is
consistent between the two candidates. Besides the returns, the files
report for every run the fraction of batch trajectories for which the gate
chose the smoother over the filter, averaged over the steps in which it
chose (``smoothed_fraction`` in ``runs.csv`` and ``summary.csv``; 1 for
``smooth`` by construction), and per model-learning step in ``steps.csv``
and ``fraction.md`` (mean over runs, every 5 steps). Output files and
resuming are as in ``experiments.table3``, and so is ``--set`` (the arm's
own ``EMConfig`` change applies on top); default ``--out results/ablation``,
whose datasets 0-2 ran with the former weight decay of 3 (resume them with
``--set em.weight_decay=3 --out results/ablation``).
"""

from __future__ import annotations

import argparse
import csv
import os

import numpy as np

from embrl_jax.stats import mean_interval
from experiments import command_line, table3

ARMS = {
    "smooth": ("p-embrl", {"gate_smoothing": False}),
    "gated": ("p-embrl", {"gate_smoothing": True, "gate_smoothing_steps": None}),
    "gated-10": ("p-embrl", {}),
    "tsr": ("tsr", {}),
}
"""Arm name -> (method, ``EMConfig`` changes)."""
DEFAULT_ARMS = ("smooth", "gated", "tsr")


def fraction_table(steps_path: str, every: int = 5) -> str:
    """Markdown: mean (± 95% CI over runs) smoothed fraction per model-learning step.

    One column per P-EMBRL arm with rows in ``steps_path`` (in ``ARMS``
    order), whichever command wrote them: a run of some arms keeps the others'.
    """
    with open(steps_path, newline="") as f:
        rows = list(csv.DictReader(f))
    arms = [a for a in ARMS if ARMS[a][0] == "p-embrl"]
    curves = {}
    for arm in arms:
        by_run: dict[tuple, dict[int, float]] = {}
        for r in rows:
            if r["method"] == arm:
                by_run.setdefault((r["dataset"], r["run"]), {})[int(r["step"])] = float(r["smoothed_fraction"])
        if by_run:
            curves[arm] = np.asarray([[c[s] for s in sorted(c)] for c in by_run.values()])
    if not curves:
        return ""
    num_steps = min(c.shape[1] for c in curves.values())
    shown = sorted(set(range(0, num_steps, every)) | {num_steps - 1})
    lines = ["| model-learning step | " + " | ".join(curves) + " |", "|---|" + "---|" * len(curves)]
    for s in shown:
        cells = []
        for c in curves.values():
            mean, half = mean_interval(c[:, s])
            cells.append(f"{float(mean):.3f} ± {float(half):.3f}")
        lines.append(f"| {s + 1} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arms", default=",".join(DEFAULT_ARMS), help=f"some of {', '.join(ARMS)}")
    table3.add_arguments(parser)
    args = parser.parse_args(argv)
    names = args.arms.split(",")
    unknown = [a for a in names if a not in ARMS]
    if unknown:
        raise SystemExit(f"--arms: unknown {unknown}; the arms are {tuple(ARMS)}")
    arms = {a: table3.config(args, ARMS[a][0], **ARMS[a][1]) for a in names}
    out = args.out or os.path.join("results", "ablation")
    command = command_line("ablation", argv)
    title = "§VII-D ablation (simulated landmark_nav): always smoothing vs ELBO-gated smoothing"
    summary = table3.run(args, arms, title, out, command)
    table = fraction_table(os.path.join(out, "steps.csv"))
    with open(os.path.join(out, "fraction.md"), "w") as f:
        f.write("# Fraction of batch trajectories whose M-steps used the smoother\n\n"
                "Mean ± 95% CI over all runs, per model-learning step.\n\n" + table)
    print(table3.markdown(summary, title, []))
    print(table)
    return summary


if __name__ == "__main__":
    main()
