"""Run-level aggregates of Fig. 1 a–e and Table 3, the way the field reports seeds, and the failed runs.

    python -m experiments.aggregate [--results results] [--record results/raw-angles]...
        [--out results/aggregate] [--reps 2000]

Reads the committed results: ``RESULTS/fig1{a..e}/metrics/<method>.csv``
(with the random return in ``setup.json``) and ``RESULTS/table3/runs.csv``
(with its ``random`` row in ``summary.csv``). A run's score is its final
return, the mean of its last two evaluations (Table 3: the return of its
policy after the offline budget), normalized per panel as ``(score -
random) / (median TSR score - random)``, so that TSR's median is 1 and
the random policy 0. A run **fails** when its normalized score is below
0.5, half of TSR's median.

Per panel and method, ``OUT/fig1.csv`` and ``OUT/table3.csv`` hold: the
seeds, the raw mean with its 95% Student-t half-width, the normalized
interquartile mean (IQM) with its 95% stratified-bootstrap interval, the
normalized mean, the number of failed runs, and the probability that a
P-EMBRL run beats a run of the method, ``P(X > Y)``, with its bootstrap
interval (Agarwal et al., NeurIPS 2021; computed by ``rliable``, the
``experiments`` extra). Table 3's strata are its datasets; the ``all``
rows of ``fig1.csv`` pool the panels as tasks (methods that ran on all
five). ``OUT/summary.md`` shows both as tables.

``OUT/failed_runs.md`` lists, one section per ``--record`` (the results of
a former default; by default ``RECORDS``) and one for ``--results`` itself
(the current default's own failures), every failed run with its failure mode read off the
run's own trace, the evidence, and the same seed's score in ``--results``
(seed ``i`` of a 10-seed run is seed ``i`` of a 5-seed run: the keys are
``split(key(0), n)[i]``, and JAX's partitionable threefry makes them
independent of ``n``). The modes:

- ``model-degrades``: the one-step model error on the newly collected
  trajectories ends above 3x its minimum over the run;
- ``ppo-stall``: otherwise, PPO's return inside the learned model (mean of
  the last two outer steps) is below half of TSR's median on the same scale
  too: the policy optimizer found nothing even in its own model;
- ``filter-diverges``: otherwise, the executing filter's estimation error
  (last two evaluations) is above 5x TSR's median in the same panel: the
  policy is good in the model but acts on a wrong belief;
- ``model-misleads``: otherwise: good in the model, a belief as good as
  TSR's, and a failure on the true system: the model (or its reward) is
  wrong where the policy goes.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os

import numpy as np

from embrl_jax.stats import mean_interval

PANELS = {"fig1a": "pendulum", "fig1b": "nonlinear_nav", "fig1c": "diff_drive", "fig1d": "lidar_nav",
          "fig1e": "two_link_arm"}  # fmt: skip
METHODS = ("tsr", "p-embrl", "ek-embrl", "or", "ror", "dreamerv3")
REFERENCE = "tsr"
RECORDS = ("raw-angles", "angle-features")  # the former defaults under results/, oldest first
CHALLENGER = "p-embrl"
FAIL_BELOW = 0.5  # normalized score under which a run has failed: half of TSR's median
DEGRADES = 3.0  # final / minimum one-step model error above which the model degraded
DIVERGES = 5.0  # estimation error / TSR's median above which the executing filter diverged
FIG1_COLUMNS = (
    "panel", "task", "method", "seeds", "mean", "ci95", "iqm", "iqm_low", "iqm_high",
    "normalized_mean", "failed", "p_improve", "p_improve_low", "p_improve_high",
)  # fmt: skip


def _rows(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def final_scores(path: str) -> tuple[dict[int, float], dict[int, dict]]:
    """Per seed of a ``metrics.csv``: the final return (mean of the last two evaluations) and its trace."""
    traces: dict[int, list[dict]] = {}
    for row in _rows(path):
        traces.setdefault(int(row["seed"]), []).append(row)
    finals, summaries = {}, {}
    for seed, rows in traces.items():
        rows.sort(key=lambda r: int(r["outer_step"]))
        last = rows[-2:]
        finals[seed] = float(np.mean([float(r["eval_return"]) for r in last]))
        errors = [float(r["model_error"]) for r in rows]
        summaries[seed] = {
            "ppo_return": float(np.mean([float(r["ppo_return"]) for r in last])),
            "estimation_error": float(np.mean([float(r["estimation_error"]) for r in last])),
            "model_error_first": errors[0],
            "model_error_min": float(np.nanmin(errors)) if not all(math.isnan(e) for e in errors) else math.nan,
            "model_error_last": errors[-1],
            "eval_returns": [float(r["eval_return"]) for r in rows],
        }
    return finals, summaries


def normalize(values, random: float, reference: float):
    """``(values - random) / (reference - random)``."""
    return (np.asarray(values, dtype=np.float64) - random) / (reference - random)


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as err:  # the experiments extra
        raise SystemExit(f"experiments.aggregate needs rliable: pip install -e '.[experiments]' ({err})") from None
    return library, metrics


def iqm_interval(scores: np.ndarray, reps: int, seed: int = 0) -> tuple[float, float, float]:
    """IQM of ``scores (runs, tasks)`` and its 95% stratified-bootstrap interval (``rliable``)."""
    library, metrics = _rliable()
    np.random.seed(seed)  # rliable draws from NumPy's global generator
    point, interval = library.get_interval_estimates(
        {"x": scores}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps
    )
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def improvement_interval(x: np.ndarray, y: np.ndarray, reps: int, seed: int = 0) -> tuple[float, float, float]:
    """``P(X > Y)`` (ties count half) of runs ``x (n, tasks)`` over ``y (m, tasks)``, with its bootstrap interval."""
    library, metrics = _rliable()
    np.random.seed(seed)
    point, interval = library.get_interval_estimates(
        {"xy": (x, y)}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=reps
    )
    return float(point["xy"][0]), float(interval["xy"][0, 0]), float(interval["xy"][1, 0])


def panel_scores(results: str, panel: str) -> tuple[dict[str, dict[int, float]], float, dict]:
    """``({method: {seed: final return}}, random return, {method: {seed: trace summary}})`` of a panel."""
    folder = os.path.join(results, panel)
    with open(os.path.join(folder, "setup.json")) as f:
        random = float(json.load(f)["setup"]["random_return"]["value"])
    scores, traces = {}, {}
    for method in METHODS:
        path = os.path.join(folder, "metrics", f"{method}.csv")
        if os.path.isfile(path):
            scores[method], traces[method] = final_scores(path)
    return scores, random, traces


def table3_scores(results: str) -> tuple[dict[str, np.ndarray], float]:
    """``({method: returns (runs, datasets)}, random return)`` of Table 3."""
    folder = os.path.join(results, "table3")
    runs: dict[str, dict[tuple[int, int], float]] = {}
    for row in _rows(os.path.join(folder, "runs.csv")):
        runs.setdefault(row["method"], {})[(int(row["run"]), int(row["dataset"]))] = float(row["return"])
    random = next(float(r["mean"]) for r in _rows(os.path.join(folder, "summary.csv")) if r["method"] == "random")
    out = {}
    for method, values in runs.items():
        num_runs = 1 + max(r for r, _ in values)
        num_datasets = 1 + max(d for _, d in values)
        if len(values) == num_runs * num_datasets:
            out[method] = np.array([[values[(r, d)] for d in range(num_datasets)] for r in range(num_runs)])
    return out, random


def _row(panel, task, method, raw: np.ndarray, norm: np.ndarray, challenger: np.ndarray | None, reps: int) -> dict:
    mean, half = mean_interval(raw.reshape(-1))
    iqm, low, high = iqm_interval(norm, reps)
    row = {
        "panel": panel, "task": task, "method": method, "seeds": raw.size, "mean": float(mean),
        "ci95": float(half), "iqm": iqm, "iqm_low": low, "iqm_high": high,
        "normalized_mean": float(np.mean(norm)), "failed": int(np.sum(norm < FAIL_BELOW)),
        "p_improve": math.nan, "p_improve_low": math.nan, "p_improve_high": math.nan,
    }  # fmt: skip
    if challenger is not None and method != CHALLENGER:
        p, p_low, p_high = improvement_interval(challenger, norm, reps)
        row.update(p_improve=p, p_improve_low=p_low, p_improve_high=p_high)
    return row


def fig1_rows(results: str, reps: int) -> list[dict]:
    """Per panel and method, and pooled over the panels (``all``), the aggregates of ``FIG1_COLUMNS``."""
    rows, pooled = [], {}
    for panel, task in PANELS.items():
        if not os.path.isdir(os.path.join(results, panel)):
            continue
        scores, random, _ = panel_scores(results, panel)
        if REFERENCE not in scores:
            continue
        reference = float(np.median(list(scores[REFERENCE].values())))
        norms = {m: normalize([s[k] for k in sorted(s)], random, reference)[:, None] for m, s in scores.items()}
        for method, s in scores.items():
            raw = np.array([s[k] for k in sorted(s)])
            rows.append(_row(panel, task, method, raw, norms[method], norms.get(CHALLENGER), reps))
            pooled.setdefault(method, {})[panel] = (raw, norms[method][:, 0])
    for method, by_panel in pooled.items():
        sizes = {len(n) for _, n in by_panel.values()}
        if len(by_panel) == len(PANELS) and len(sizes) == 1:
            norm = np.stack([by_panel[p][1] for p in PANELS], axis=1)
            raw = np.stack([by_panel[p][0] for p in PANELS], axis=1)
            ours = pooled.get(CHALLENGER)
            challenger = np.stack([ours[p][1] for p in PANELS], axis=1) if ours and len(ours) == len(PANELS) else None
            row = _row("all", "a-e", method, raw, norm, challenger, reps)
            row.update(mean=math.nan, ci95=math.nan)  # raw returns do not pool across tasks
            rows.append(row)
    return rows


def table3_rows(results: str, reps: int) -> list[dict]:
    """Table 3's aggregates, its datasets the bootstrap's strata."""
    if not os.path.isfile(os.path.join(results, "table3", "runs.csv")):
        return []
    scores, random = table3_scores(results)
    if REFERENCE not in scores:
        return []
    reference = float(np.median(scores[REFERENCE]))
    norms = {m: normalize(s, random, reference) for m, s in scores.items()}
    return [
        _row("table3", "landmark_nav", m, scores[m], norms[m], norms.get(CHALLENGER), reps)
        for m in METHODS if m in scores
    ]  # fmt: skip


def failure_mode(normalized_ppo: float, trace: dict, reference_estimation: float) -> str:
    """The failure mode of a failed run from its trace (see the module docstring).

    ``trace``: ``model_error_min``, ``model_error_last`` and
    ``estimation_error`` (NaN where undefined); ``reference_estimation``:
    TSR's median estimation error on the same panel.
    """
    low, last = trace["model_error_min"], trace["model_error_last"]
    if not math.isnan(low) and last > DEGRADES * low:
        return "model-degrades"
    if normalized_ppo < FAIL_BELOW:
        return "ppo-stall"
    if trace["estimation_error"] > DIVERGES * reference_estimation:  # False for NaN
        return "filter-diverges"
    return "model-misleads"


def failed_runs(record: str, results: str) -> list[dict]:
    """Every failed run of the Fig. 1 panels in ``record``, with its mode, evidence and the seed's score in ``results``."""
    out = []
    for panel, task in PANELS.items():
        if not os.path.isdir(os.path.join(record, panel)):
            continue
        scores, random, traces = panel_scores(record, panel)
        reference = float(np.median(list(scores[REFERENCE].values())))
        reference_estimation = float(np.median([t["estimation_error"] for t in traces[REFERENCE].values()]))
        new = panel_scores(results, panel) if os.path.isdir(os.path.join(results, panel)) else None
        new_reference = float(np.median(list(new[0][REFERENCE].values()))) if new and REFERENCE in new[0] else None
        for method, by_seed in scores.items():
            for seed, score in sorted(by_seed.items()):
                norm = float(normalize(score, random, reference))
                if norm >= FAIL_BELOW:
                    continue
                trace = traces[method][seed]
                ppo_norm = float(normalize(trace["ppo_return"], random, reference))
                row = {
                    "panel": panel, "task": task, "method": method, "seed": seed, "return": score,
                    "normalized": norm, "mode": failure_mode(ppo_norm, trace, reference_estimation),
                    "ppo_return": trace["ppo_return"], "estimation_error": trace["estimation_error"],
                    "ppo_normalized": ppo_norm, "model_error": (trace["model_error_first"], trace["model_error_min"],
                                                                trace["model_error_last"]),
                    "new_return": math.nan, "new_normalized": math.nan,
                }  # fmt: skip
                if new and method in new[0] and seed in new[0][method] and new_reference is not None:
                    row["new_return"] = new[0][method][seed]
                    row["new_normalized"] = float(normalize(row["new_return"], new[1], new_reference))
                out.append(row)
    return out


def table3_failed_runs(record: str, results: str) -> list[dict]:
    """Every failed trial of Table 3 in ``record`` (mode from its final PPO return; no per-step model error)."""
    path = os.path.join(record, "table3", "runs.csv")
    if not os.path.isfile(path):
        return []
    scores, random = table3_scores(record)
    reference = float(np.median(scores[REFERENCE]))
    new = table3_scores(results) if os.path.isfile(os.path.join(results, "table3", "runs.csv")) else None
    new_reference = float(np.median(new[0][REFERENCE])) if new and REFERENCE in new[0] else None
    rows = _rows(path)
    reference_estimation = float(np.median([float(r["estimation_error"]) for r in rows if r["method"] == REFERENCE]))
    out = []
    for row in rows:
        method, score = row["method"], float(row["return"])
        norm = float(normalize(score, random, reference))
        if norm >= FAIL_BELOW or method not in METHODS:
            continue
        ppo_return = float(row["ppo_return"])
        ppo_norm = float(normalize(ppo_return, random, reference))
        error = float(row["model_error"]) if row["model_error"] else math.nan
        estimation = float(row["estimation_error"]) if row["estimation_error"] else math.nan
        trace = {"model_error_min": math.nan, "model_error_last": error, "estimation_error": estimation}
        entry = {
            "panel": "table3", "task": "landmark_nav", "method": method,
            "seed": f"{row['dataset']}/{row['run']}", "return": score, "normalized": norm,
            "mode": failure_mode(ppo_norm, trace, reference_estimation), "ppo_return": ppo_return,
            "estimation_error": estimation,
            "ppo_normalized": ppo_norm, "model_error": (math.nan, math.nan, error),
            "new_return": math.nan, "new_normalized": math.nan,
        }  # fmt: skip
        run, dataset = int(row["run"]), int(row["dataset"])
        ran = new and method in new[0] and run < new[0][method].shape[0] and dataset < new[0][method].shape[1]
        if ran and new_reference is not None:  # a partial rerun leaves the rest NaN
            entry["new_return"] = float(new[0][method][run, dataset])
            entry["new_normalized"] = float(normalize(entry["new_return"], new[1], new_reference))
        out.append(entry)
    return out


def _fmt(x: float, digits: int = 2) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def summary_markdown(fig1: list[dict], table3: list[dict]) -> str:
    """The aggregates as Markdown tables."""
    lines = [
        "# Aggregates over seeds (generated by `python -m experiments.aggregate`; do not edit)",
        "",
        "Normalized score: (final return - random) / (median TSR final return - random) per panel. IQM:",
        "interquartile mean of the normalized scores, [95% stratified-bootstrap interval]. P(P-EMBRL > X):",
        f"the probability that a P-EMBRL run beats a run of X. Failed: runs below {FAIL_BELOW} normalized.",
        "Mean ± 95% Student-t interval of the raw final returns beside them.",
        "",
        "| panel | method | seeds | mean ± 95% t | IQM [95% CI] | failed | P(P-EMBRL > X) [95% CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in fig1 + table3:
        raw = "" if math.isnan(r["mean"]) else f"{r['mean']:.2f} ± {r['ci95']:.2f}"
        p = "" if math.isnan(r["p_improve"]) else (
            f"{r['p_improve']:.2f} [{r['p_improve_low']:.2f}, {r['p_improve_high']:.2f}]")
        lines.append(
            f"| {r['panel']} ({r['task']}) | {r['method']} | {r['seeds']} | {raw} | "
            f"{r['iqm']:.2f} [{r['iqm_low']:.2f}, {r['iqm_high']:.2f}] | {r['failed']}/{r['seeds']} | {p} |"
        )
    return "\n".join(lines) + "\n"


FAILED_TITLE = "# Failed runs of former defaults (generated by `python -m experiments.aggregate`; do not edit)"


def failed_markdown(rows: list[dict], record: str, results: str) -> str:
    """The failed runs of the record as a Markdown section (its table and the count of each mode).

    With ``record == results`` (the current default's own failures) the last column is left out.
    """
    current = record == results
    lines = [
        f"## `{record}`" + (" (the current default)" if current else ""),
        "",
        f"Every run of `{record}` whose normalized final score is below {FAIL_BELOW}, its failure mode read",
        "off its own trace (see `experiments/aggregate.py`)" + ("." if current else ", and the same seed's score in"),
        ("" if current else f"`{results}`. ") + "In-model: PPO's return inside the learned model (last two outer steps), on the same",
        "normalized scale. Model error: one-step error on the newly collected trajectories, first / min / last",
        "(Table 3: on the dataset's true states after the offline budget); estimation error: the executing filter's",
        "squared error against the true state. Table 3's seed is dataset/run.",
        "",
        "| panel | method | seed | return (normalized) | mode | in-model (normalized) | model error | estimation error"
        + (" |" if current else " | new default |"),
        "|---|---|---|---|---|---|---|---|" + ("" if current else "---|"),
    ]
    for r in rows:
        first, low, last = r["model_error"]
        if math.isnan(first):
            errors = "" if math.isnan(last) else f"{last:.4f} (final)"
        else:
            errors = f"{first:.4f} / {low:.4f} / {last:.4f}"
        new = "" if math.isnan(r["new_return"]) else f"{r['new_return']:.1f} ({r['new_normalized']:.2f})"
        lines.append(
            f"| {r['panel']} ({r['task']}) | {r['method']} | {r['seed']} | {r['return']:.1f} ({r['normalized']:.2f})"
            f" | {r['mode']} | {r['ppo_return']:.1f} ({r['ppo_normalized']:.2f}) | {errors} | {_fmt(r['estimation_error'], 3)}"
            + (" |" if current else f" | {new} |")
        )
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["mode"]] = counts.get(r["mode"], 0) + 1
    lines += ["", "Modes: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + "."]
    return "\n".join(lines) + "\n"


def _write_csv(path: str, rows: list[dict], columns) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(columns)
        for r in rows:
            writer.writerow([_fmt(r[c], 4) if isinstance(r[c], float) else r[c] for c in columns])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.aggregate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default="results")
    parser.add_argument("--record", action="append", default=None,
                        help="a former default's results (repeatable; default: results/raw-angles, "
                        "results/angle-features)")
    parser.add_argument("--out", default=os.path.join("results", "aggregate"))
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    fig1, table3 = fig1_rows(args.results, args.reps), table3_rows(args.results, args.reps)
    _write_csv(os.path.join(args.out, "fig1.csv"), fig1, FIG1_COLUMNS)
    _write_csv(os.path.join(args.out, "table3.csv"), table3, FIG1_COLUMNS)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(summary_markdown(fig1, table3))
    records = args.record or [os.path.join("results", name) for name in RECORDS]
    sections, count = [FAILED_TITLE + "\n"], 0
    for record in [*records, args.results]:
        failed = failed_runs(record, args.results) + table3_failed_runs(record, args.results)
        sections.append(failed_markdown(failed, record, args.results))
        count += len(failed)
    with open(os.path.join(args.out, "failed_runs.md"), "w") as f:
        f.write("\n".join(sections))
    print(f"wrote {args.out}: {len(fig1)} Fig. 1 rows, {len(table3)} Table 3 rows, {count} failed runs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
