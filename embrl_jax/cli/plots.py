"""Learning curves of run folders: evaluation return vs real environment steps (``curve.png``).

Each curve is the mean over seeds with its 95% Student-t interval as a band,
over the outer steps that every seed has reached.
"""

from __future__ import annotations

import os
import typing

from embrl_jax.cli.runs import (
    METRICS,
    RunError,
    complete_through,
    read_metrics,
    read_run,
)
from embrl_jax.stats import mean_interval


class Curve(typing.NamedTuple):
    label: str
    env: str
    env_steps: typing.Any  # (T,)
    returns: typing.Any  # (S, T) evaluation return per seed and outer step


def load_curve(directory: str) -> Curve:
    """Evaluation returns of a run folder, over the outer steps that every seed has reached."""
    run = read_run(directory)
    return metrics_curve(os.path.join(directory, METRICS), run.seeds, run.config.method, run.env)


def metrics_curve(path: str, seeds: int, label: str, env: str) -> Curve:
    """The ``Curve`` of a metrics.csv at ``path`` of ``seeds`` seeds, over the outer steps every seed has reached."""
    import numpy as np

    rows = read_metrics(path)
    last = complete_through(rows, seeds)
    table = np.full((seeds, last), np.nan)
    steps = np.zeros(last)
    for r in rows:
        k = int(r["outer_step"])
        if 1 <= k <= last:
            table[int(r["seed"]), k - 1] = float(r["eval_return"])
            steps[k - 1] = float(r["env_steps"])
    return Curve(label, env, steps, table)


def draw_curves(ax, curves: list[Curve], colors: list[str] | None = None) -> None:
    """Draws each curve on a matplotlib ``ax``: mean return over seeds, 95% t-interval band (``colors``: one each)."""
    for i, curve in enumerate(curves):
        color = colors[i] if colors is not None else f"C{i % 10}"
        if curve.returns.shape[1] == 0:
            ax.plot([], [], color=color, label=f"{curve.label} (no data yet)")
            continue
        mean, half = mean_interval(curve.returns)
        seeds = curve.returns.shape[0]
        label = f"{curve.label} ({seeds} seed{'s' if seeds > 1 else ''})"
        ax.plot(curve.env_steps, mean, color=color, lw=1.8, marker="o" if len(mean) == 1 else None, ms=3, label=label)
        if seeds > 1:
            ax.fill_between(curve.env_steps, mean - half, mean + half, color=color, alpha=0.2, lw=0)


def plot_curves(curves: list[Curve], path: str) -> None:
    """Draws learning curves: mean evaluation return vs environment steps, 95% t-interval band."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 3.4), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    draw_curves(ax, curves)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(f"{', '.join(dict.fromkeys(c.env for c in curves))}: mean and 95% t-interval over seeds", fontsize=9)
    ax.grid(alpha=0.3, lw=0.5)
    ax.spines[["top", "right"]].set_visible(False)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    ax.legend(frameon=False, fontsize=8)
    tmp = f"{path}.tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, path)


def plot_runs(directories: list[str], path: str) -> int:
    """Draws one curve per run folder into ``path`` (labels: method, plus the folder where methods repeat)."""
    curves = [load_curve(d) for d in directories]
    labels = [c.label for c in curves]
    curves = [
        c._replace(label=f"{c.label} ({os.path.basename(os.path.normpath(d))})") if labels.count(c.label) > 1 else c
        for c, d in zip(curves, directories)
    ]
    try:
        plot_curves(curves, path)
    except OSError as err:
        raise RunError(f"cannot write {path}: {err.strerror or err}") from None
    return len(curves)
