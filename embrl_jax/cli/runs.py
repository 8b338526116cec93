"""Run folders of the ``embrl`` command: their layout, config.json and metrics.csv.

A run folder holds::

    config.json    the resolved run: the task and all its constants (and the
                   ones given as --env-arg), method, seeds, base seed,
                   checkpoint interval, every TrainConfig setting (em, ppo
                   nested); a resume rebuilds the run from it alone
    metrics.csv    one row per seed and outer step: method, seed (the index i
                   of split(key(seed), seeds)[i]), outer_step, env_steps,
                   eval_return, then the other train.Metrics fields in order
    checkpoints/   orbax checkpoints of the seed-batched TrainState,
                   step_<outer step>/ (step_0 is the initial state)
    curve.png      evaluation return vs real environment steps, mean and 95%
                   Student-t interval over seeds

``driver.execute`` fills a run folder, ``plots`` draws its curve.png. JSON
values in ``config.json`` are converted by the field's type annotation
(``from_json``), as ``flags.parse_value`` converts command-line text.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import tempfile
import typing

from embrl_jax.cli.flags import optional_inner, tuple_items

CONFIG = "config.json"
METRICS = "metrics.csv"
CHECKPOINTS = "checkpoints"
CURVE = "curve.png"
COMPARE = "compare.json"
FORMAT = "embrl-run/1"


class RunError(ValueError):
    """A run folder or a setting that the command cannot use (exit code 2)."""


# ------------------------------------------------------------------ typed JSON


def from_json(value, hint):
    """A ``config.json`` value as a value of the annotated type (JSON lists become tuples)."""
    if dataclasses.is_dataclass(hint):
        return dataclass_from_dict(hint, value)
    inner = optional_inner(hint)
    if inner is not None:
        return None if value is None else from_json(value, inner)
    items = tuple_items(hint)
    if items is not None and isinstance(value, list):
        each, fixed = items
        hints = [each] * len(value) if fixed is None else list(fixed) + [None] * max(0, len(value) - len(fixed))
        return tuple(from_json(v, h) for v, h in zip(value, hints))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def dataclass_from_dict(cls, data: dict, where: str = ""):
    """Builds the (nested) dataclass ``cls`` from ``data`` (lists become tuples; absent fields keep defaults).

    Raises:
      RunError: for a setting ``cls`` does not have.
      ValueError: from the class's own validation.
    """
    if not isinstance(data, dict):
        raise RunError(f"{where or cls.__name__} must be a JSON object, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise RunError(f"{where or cls.__name__} has unknown setting(s) {unknown}")
    values = {}
    for name in names:
        if name in data:
            hint = hints[name]
            value = data[name]
            values[name] = (
                dataclass_from_dict(hint, value, f"{where}.{name}" if where else name)
                if dataclasses.is_dataclass(hint)
                else from_json(value, hint)
            )
    return cls(**values)


# -------------------------------------------------------------------- the run


@dataclasses.dataclass(frozen=True)
class Run:
    """Everything that determines a run's results (what ``config.json`` holds)."""

    env: str
    env_kwargs: dict  # constants the user overrode (informational)
    env_constants: dict  # every constant of the task (what a resume rebuilds it from)
    seeds: int
    seed: int
    checkpoint_every: int
    config: typing.Any  # TrainConfig

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "env": self.env,
            "env_kwargs": self.env_kwargs,
            "env_constants": self.env_constants,
            "method": self.config.method,
            "seeds": self.seeds,
            "seed": self.seed,
            "checkpoint_every": self.checkpoint_every,
            "config": dataclasses.asdict(self.config),
        }


def env_field_types(env_name: str) -> dict:
    """``{constant: annotation}`` of a registered task."""
    import envs

    cls = type(envs.make(env_name))
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def make_env(env_name: str, constants: dict):
    """The task with its constants (JSON lists become tuples); ValueError from ``envs.make``."""
    import envs

    if env_name not in envs.names() + envs.brax_names():
        raise RunError(f"unknown task {env_name!r}; known tasks: {', '.join(envs.names() + envs.brax_names())}")
    hints = env_field_types(env_name)
    return envs.make(env_name, **{k: from_json(v, hints.get(k)) for k, v in constants.items()})


def env_constants(env) -> dict:
    return {f.name: getattr(env, f.name) for f in dataclasses.fields(env)}


def read_run(directory: str) -> Run:
    """Reads and checks ``config.json`` of a run folder.

    Raises:
      RunError: missing, unreadable or inconsistent, naming the problem.
      ValueError: from the config classes' validation.
    """
    from embrl_jax.train import TrainConfig

    path = os.path.join(directory, CONFIG)
    if not os.path.isdir(directory):
        raise RunError(f"no run folder {directory}")
    if not os.path.isfile(path):
        raise RunError(f"{directory} is not a run folder: it has no {CONFIG}")
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunError(f"cannot read {path}: {err}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise RunError(f"{path} is not an embrl run config (format {FORMAT!r})")
    missing = [k for k in ("env", "env_constants", "seeds", "seed", "checkpoint_every", "config") if k not in data]
    if missing:
        raise RunError(f"{path} lacks {', '.join(missing)}")
    config = dataclass_from_dict(TrainConfig, data["config"], "config")
    if data.get("method", config.method) != config.method:
        raise RunError(f"{path}: method {data['method']!r} disagrees with config.method {config.method!r}")
    for name in ("seeds", "checkpoint_every"):
        if not isinstance(data[name], int) or isinstance(data[name], bool) or data[name] <= 0:
            raise RunError(f"{path}: {name} must be a positive int, got {data[name]!r}")
    if not isinstance(data["seed"], int) or isinstance(data["seed"], bool):
        raise RunError(f"{path}: seed must be an int, got {data['seed']!r}")
    if not isinstance(data["env_constants"], dict):
        raise RunError(f"{path}: env_constants must be a JSON object")
    return Run(
        env=data["env"],
        env_kwargs=data.get("env_kwargs", {}),
        env_constants=data["env_constants"],
        seeds=data["seeds"],
        seed=data["seed"],
        checkpoint_every=data["checkpoint_every"],
        config=config,
    )


def _fsync_write(path: str, text: str) -> None:
    """Writes ``text`` to ``path`` atomically (temporary file, fsync, rename)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path: str, data: dict) -> None:
    _fsync_write(path, json.dumps(data, indent=2) + "\n")


def write_run(directory: str, run: Run, created: str | None = None) -> None:
    data = run.to_json()
    if created:
        data["created"] = created
    write_json(os.path.join(directory, CONFIG), data)


def run_created(directory: str) -> str | None:
    try:
        with open(os.path.join(directory, CONFIG)) as f:
            return json.load(f).get("created")
    except (OSError, ValueError):
        return None


def make_out(out: str) -> None:
    """Creates the folder and proves it writable (RunError naming the problem)."""
    try:
        os.makedirs(out, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as err:
        raise RunError(f"cannot write to output folder {out}: {err.strerror or err}") from None


def expand_runs(directories: list[str]) -> list[str]:
    """Run folders, with a ``compare`` folder replaced by its methods' folders (RunError for others)."""
    out = []
    for d in directories:
        if os.path.isfile(os.path.join(d, CONFIG)):
            out.append(d)
        elif os.path.isfile(os.path.join(d, COMPARE)):
            try:
                with open(os.path.join(d, COMPARE)) as f:
                    methods = json.load(f)["methods"]
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise RunError(f"cannot read {os.path.join(d, COMPARE)}: {err}") from None
            out += [os.path.join(d, m) for m in methods if os.path.isfile(os.path.join(d, m, CONFIG))]
        else:
            raise RunError(f"{d} is not a run folder: it has no {CONFIG}")
    return out


# ----------------------------------------------------------------- metrics.csv


def metric_columns() -> list[str]:
    """``method, seed, outer_step, env_steps, eval_return``, then the other ``Metrics`` fields."""
    from embrl_jax.train import Metrics

    first = ["env_steps", "eval_return"]
    return ["method", "seed", "outer_step", *first, *(f for f in Metrics._fields if f not in first)]


def metric_rows(method: str, first_step: int, metrics) -> list[list[str]]:
    """Rows of a chunk's host-side ``Metrics`` (each field ``(S, K)``), step-major, seeds inside.

    Floats are written in the shortest form that reads back to the same
    float32 (or float64) value, so equal runs give byte-equal files.
    """
    columns = metric_columns()[3:]
    fields = [getattr(metrics, name) for name in columns]
    num_seeds, length = fields[0].shape
    return [
        [method, str(s), str(first_step + k), *(str(f[s, k]) for f in fields)]
        for k in range(length)
        for s in range(num_seeds)
    ]


def _csv_text(rows) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def start_metrics(path: str) -> None:
    _fsync_write(path, _csv_text([metric_columns()]))


def append_metrics(path: str, rows) -> None:
    """Appends rows and makes them durable before returning."""
    with open(path, "a") as f:
        f.write(_csv_text(rows))
        f.flush()
        os.fsync(f.fileno())


def _metrics_text(path: str) -> str:
    """The file's complete lines: a last line without its newline is a write torn by a crash."""
    try:
        with open(path, newline="") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as err:
        raise RunError(f"cannot read {path}: {err}") from None
    return text if text.endswith("\n") else text[: text.rfind("\n") + 1]


# Columns added after run folders were first written: a file without them reads with those cells empty
# (and a resumed run rewrites it with the current header, see truncate_metrics).
# (The last six are metrics.DREAMER_FIELDS, written out so that this module does not import jax.)
LATER_COLUMNS = (
    "num_dropped", "num_gated", "noise_variance",
    "wm_rec", "wm_reward", "wm_continue", "wm_dyn", "wm_rep", "policy_entropy",
)


def read_metrics(path: str) -> list[dict]:
    """The rows of a ``metrics.csv`` as dicts of strings; RunError for a foreign header or a malformed row.

    A file from before ``LATER_COLUMNS`` existed reads with those cells ``""``.
    """
    reader = csv.reader(io.StringIO(_metrics_text(path)))
    header = next(reader, None)
    rows = [r for r in reader if r]
    columns = metric_columns()
    older = [c for c in columns if c not in LATER_COLUMNS or c in (header or [])]
    if header != columns and header != older:
        raise RunError(f"{path} has columns {header}, expected {columns}")
    bad = [r for r in rows if len(r) != len(header)]
    if bad:
        raise RunError(f"{path} has a malformed row: {','.join(bad[0])}")
    return [{c: "" for c in columns} | dict(zip(header, r)) for r in rows]


def complete_through(rows: list[dict], num_seeds: int) -> int:
    """The largest m such that every seed has a row for each outer step 1..m."""
    have: dict[int, set] = {}
    for r in rows:
        have.setdefault(int(r["outer_step"]), set()).add(int(r["seed"]))
    m = 0
    while have.get(m + 1) == set(range(num_seeds)):
        m += 1
    return m


def truncate_metrics(path: str, last_step: int) -> int:
    """Keeps the first row of each (seed, step) with step <= ``last_step``; returns how many rows were dropped.

    Rewrites the file (atomically) only if something changes, a torn last line included.
    """
    rows = read_metrics(path)
    seen, kept = set(), []
    for r in rows:
        key = (int(r["seed"]), int(r["outer_step"]))
        if key[1] <= last_step and key not in seen:
            seen.add(key)
            kept.append(r)
    columns = metric_columns()
    text = _csv_text([columns, *([r[c] for c in columns] for r in kept)])
    with open(path, newline="") as f:
        if f.read() != text:
            _fsync_write(path, text)
    return len(rows) - len(kept)
