"""Run folders of the ``embrl`` command, and the loop that fills them.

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

``execute`` trains a checked ``Plan`` in jit-compiled chunks, checkpointing
after each; ``cli`` resolves flags and folders into plans.

Settings travel as text on the command line and as JSON in ``config.json``;
both are converted by the field's type annotation (``int``, ``float``,
``bool``, ``str``, ``tuple[int, ...]``, ``tuple[float, float]``,
``int | None``):

>>> parse_value("32,32", tuple[int, ...]), parse_value("none", int | None), parse_value("off", bool)
((32, 32), None, False)
>>> format_value((32, 32)), format_value(None), format_value(True)
('32,32', 'none', 'true')
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import io
import json
import os
import sys
import tempfile
import time
import types
import typing

from embrl_jax.stats import describe, mean_interval

CONFIG = "config.json"
METRICS = "metrics.csv"
CHECKPOINTS = "checkpoints"
CURVE = "curve.png"
COMPARE = "compare.json"
FORMAT = "embrl-run/1"

class RunError(ValueError):
    """A run folder or a setting that the command cannot use (exit code 2)."""


# ----------------------------------------------------------------- typed values


def _optional_inner(hint):
    """``X`` for ``X | None`` (or ``Optional[X]``), else None."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0]
    return None


def _tuple_items(hint):
    """``(item_type, None)`` for ``tuple[X, ...]``, ``(None, (X, Y))`` for fixed tuples, else None."""
    if typing.get_origin(hint) is not tuple:
        return None
    args = typing.get_args(hint)
    if len(args) == 2 and args[1] is Ellipsis:
        return args[0], None
    return None, args


def supported(hint) -> bool:
    """Whether ``parse_value`` handles the annotation ``hint``."""
    if hint in (int, float, bool, str):
        return True
    inner = _optional_inner(hint)
    if inner is not None:
        return supported(inner)
    items = _tuple_items(hint)
    if items is not None:
        each, fixed = items
        return supported(each) if fixed is None else all(supported(h) for h in fixed)
    return False


def parse_value(text: str, hint):
    """Converts command-line text to a value of the annotated type (ValueError if it is not one)."""
    if hint is bool:
        lowered = text.strip().lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"expected true or false, got {text!r}")
    if hint is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"expected an int, got {text!r}") from None
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"expected a number, got {text!r}") from None
    if hint is str:
        return text
    inner = _optional_inner(hint)
    if inner is not None:
        return None if text.strip().lower() == "none" else parse_value(text, inner)
    items = _tuple_items(hint)
    if items is not None:
        parts = [p.strip() for p in text.split(",")] if text.strip() else []
        each, fixed = items
        if fixed is None:
            return tuple(parse_value(p, each) for p in parts)
        if len(parts) != len(fixed):
            raise ValueError(f"expected {len(fixed)} comma-separated values, got {text!r}")
        return tuple(parse_value(p, h) for p, h in zip(parts, fixed))
    raise TypeError(f"no text form for values of type {hint!r}")


def format_value(value) -> str:
    """The command-line text of a value (``parse_value``'s inverse)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(format_value(v) for v in value)
    return str(value)


def _from_json(value, hint):
    if dataclasses.is_dataclass(hint):
        return dataclass_from_dict(hint, value)
    inner = _optional_inner(hint)
    if inner is not None:
        return None if value is None else _from_json(value, inner)
    items = _tuple_items(hint)
    if items is not None and isinstance(value, list):
        each, fixed = items
        hints = [each] * len(value) if fixed is None else list(fixed) + [None] * max(0, len(value) - len(fixed))
        return tuple(_from_json(v, h) for v, h in zip(value, hints))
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
                else _from_json(value, hint)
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

    if env_name not in envs.names():
        raise RunError(f"unknown task {env_name!r}; known tasks: {', '.join(envs.names())}")
    hints = env_field_types(env_name)
    return envs.make(env_name, **{k: _from_json(v, hints.get(k)) for k, v in constants.items()})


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


def read_metrics(path: str) -> list[dict]:
    """The rows of a ``metrics.csv`` as dicts of strings; RunError for a foreign header or a malformed row."""
    reader = csv.reader(io.StringIO(_metrics_text(path)))
    header = next(reader, None)
    rows = [r for r in reader if r]
    if header != metric_columns():
        raise RunError(f"{path} has columns {header}, expected {metric_columns()}")
    bad = [r for r in rows if len(r) != len(header)]
    if bad:
        raise RunError(f"{path} has a malformed row: {','.join(bad[0])}")
    return [dict(zip(header, r)) for r in rows]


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


# ---------------------------------------------------------------------- curves


class Curve(typing.NamedTuple):
    label: str
    env: str
    env_steps: typing.Any  # (T,)
    returns: typing.Any  # (S, T) evaluation return per seed and outer step


def load_curve(directory: str) -> Curve:
    """Evaluation returns of a run folder, over the outer steps that every seed has reached."""
    import numpy as np

    run = read_run(directory)
    rows = read_metrics(os.path.join(directory, METRICS))
    last = complete_through(rows, run.seeds)
    table = np.full((run.seeds, last), np.nan)
    steps = np.zeros(last)
    for r in rows:
        k = int(r["outer_step"])
        if 1 <= k <= last:
            table[int(r["seed"]), k - 1] = float(r["eval_return"])
            steps[k - 1] = float(r["env_steps"])
    return Curve(run.config.method, run.env, steps, table)


def plot_curves(curves: list[Curve], path: str) -> None:
    """Draws learning curves: mean evaluation return vs environment steps, 95% t-interval band."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 3.4), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, curve in enumerate(curves):
        color = f"C{i % 10}"
        if curve.returns.shape[1] == 0:
            ax.plot([], [], color=color, label=f"{curve.label} (no data yet)")
            continue
        mean, half = mean_interval(curve.returns)
        seeds = curve.returns.shape[0]
        label = f"{curve.label} ({seeds} seed{'s' if seeds > 1 else ''})"
        ax.plot(curve.env_steps, mean, color=color, lw=1.8, marker="o" if len(mean) == 1 else None, ms=3, label=label)
        if seeds > 1:
            ax.fill_between(curve.env_steps, mean - half, mean + half, color=color, alpha=0.2, lw=0)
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


def _clock(seconds: float) -> str:
    seconds = int(round(max(seconds, 0.0)))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class Progress:
    """A text progress bar over outer steps: latest mean evaluation return and an ETA.

    On a terminal it redraws one line with ``\\r``; otherwise it prints a line
    per update. The ETA uses the time per step after the first update (which
    includes compilation), so it is shown from the second update on.
    """

    def __init__(self, total: int, start: int, stream=None, enabled: bool = True, width: int = 24):
        self.total, self.start, self.width, self.enabled = total, start, width, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.first: tuple[float, int] | None = None
        self.shown = 0

    def update(self, step: int, eval_return: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, step)
        if step > self.first[1]:
            eta = _clock((now - self.first[0]) / (step - self.first[1]) * (self.total - step))
        else:
            eta = "0:00:00" if step >= self.total else "-:--:--"
        filled = int(self.width * step / self.total)
        line = (
            f"[{'#' * filled}{'.' * (self.width - filled)}] {step}/{self.total} outer steps | "
            f"eval return {eval_return:.2f} | {_clock(now - self.t0)} elapsed, ETA {eta}"
        )
        if self.tty:
            self.stream.write("\r" + line.ljust(self.shown))
            self.shown = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self.shown:
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------- driving


class Plan(typing.NamedTuple):
    """A checked run, ready to execute: nothing has been written for it yet."""

    out: str
    run: Run
    train: typing.Any  # a Trainer: make_trainer(env, run.config)
    resume: bool
    restore_step: int | None  # the checkpoint to continue from (None: from train.init)
    config_changed: bool  # a resume with a new num_outer_steps rewrites config.json


def devices(count: int | None = None):
    """The first ``count`` devices (all of them by default); RunError for an impossible count."""
    import jax

    available = jax.devices()
    if count is None:
        return available
    if not 1 <= count <= len(available):
        raise RunError(f"--num-devices must be in 1..{len(available)}, got {count}")
    return available[:count]


def seed_sharding(seeds: int, devices_):
    """The seed axis sharded over ``devices_``; replicated, with a note, when they do not divide the seeds."""
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices_), ("seeds",))
    if seeds % len(devices_) == 0:
        return NamedSharding(mesh, PartitionSpec("seeds")), None
    note = f"{seeds} seed(s) do not divide over {len(devices_)} devices; every device runs all seeds (replicated)"
    return NamedSharding(mesh, PartitionSpec()), note


def barrier(name: str) -> None:
    """Waits for every process (a no-op on one host)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def to_host(tree):
    """A (seed-sharded) pytree as NumPy arrays, on every process."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def init_fn(run: Run, train, sharding):
    """Jitted ``() -> TrainState`` of all seeds laid out by ``sharding`` (keys made inside: equal on every host)."""
    import jax

    seed, seeds = run.seed, run.seeds
    return jax.jit(lambda: jax.vmap(train.init)(jax.random.split(jax.random.key(seed), seeds)), out_shardings=sharding)


@contextlib.contextmanager
def quiet_failure():
    """Holds back what the block writes to file descriptor 2; replays it unless the block raised.

    When orbax fails on a corrupt checkpoint, reads still in flight end in
    tracebacks printed from tensorstore's threads; the one-line error says it all.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    failed = False
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        except BaseException:
            failed = True
            time.sleep(0.5)  # let the in-flight reads end while their noise is held
            raise
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            if not failed:
                held.seek(0)
                os.write(2, held.read())


def restore_state(directory: str, run: Run, train, sharding, step: int | None = None):
    """The seed-batched ``TrainState`` of a run folder's checkpoint (default the latest) and its step.

    Raises:
      CheckpointError: missing, corrupt or mismatched (one line, nothing printed).
      RunError: a checkpoint whose state is of another outer step than its name.
    """
    import jax
    import numpy as np

    from embrl_jax import checkpoint

    ckpt_dir = os.path.join(directory, CHECKPOINTS)
    step = checkpoint.latest_step(ckpt_dir) if step is None else step
    if step is None:
        raise checkpoint.CheckpointError(f"no checkpoint found in {ckpt_dir}")
    like = init_fn(run, train, sharding)()
    with quiet_failure():
        state = jax.device_put(checkpoint.restore(ckpt_dir, like, step), sharding)
    got = np.unique(to_host(state.outer_step)).tolist()
    if got != [step]:
        raise RunError(f"the checkpoint of step {step} in {ckpt_dir} holds outer step(s) {got}")
    return state, step


def make_out(out: str) -> None:
    """Creates the folder and proves it writable (RunError naming the problem)."""
    try:
        os.makedirs(out, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as err:
        raise RunError(f"cannot write to output folder {out}: {err.strerror or err}") from None


def _start(plan: Plan, sharding, say) -> tuple[typing.Any, int]:
    """The state a planned run starts from and its outer step: a fresh ``init`` (folder written) or a checkpoint."""
    import jax

    from embrl_jax import checkpoint

    run, out = plan.run, plan.out
    main = jax.process_index() == 0
    metrics = os.path.join(out, METRICS)
    if plan.restore_step is None:
        barrier("embrl:checked")
        if main:
            make_out(out)
            if not plan.resume:
                write_run(out, run, created=datetime.datetime.now().isoformat(timespec="seconds"))
            elif plan.config_changed:
                write_run(out, run, created=run_created(out))
            start_metrics(metrics)
        barrier("embrl:started")
        state, step = init_fn(run, plan.train, sharding)(), 0
        checkpoint.save(os.path.join(out, CHECKPOINTS), 0, state, overwrite=True)
    else:
        state, step = restore_state(out, run, plan.train, sharding, plan.restore_step)
        if main:
            dropped = truncate_metrics(metrics, step)
            if dropped:
                say(f"embrl: note: dropped {dropped} metrics.csv row(s) past outer step {step}, the checkpoint resumed")
            if plan.config_changed:
                write_run(out, run, created=run_created(out))
        barrier("embrl:resumed")
    return state, step


def execute(plan: Plan, devices_, keep: int = 3, combined: str | None = None) -> int:
    """Trains a planned run to its ``num_outer_steps`` in checkpointed chunks; returns the exit code.

    Each chunk of ``checkpoint_every`` outer steps is one jitted call (compiled
    once per chunk length); after it the checkpoint is saved, then the chunk's
    rows are appended to metrics.csv, then checkpoints beyond the newest
    ``keep`` (0: none) are deleted. ``combined``: a compare folder whose
    curve.png is redrawn at the end.
    """
    import jax
    import numpy as np

    from embrl_jax import checkpoint

    run, out, config = plan.run, plan.out, plan.run.config
    main = jax.process_index() == 0
    sharding, note = seed_sharding(run.seeds, devices_)
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if main else (lambda m: None)
    ckpt_dir, metrics = os.path.join(out, CHECKPOINTS), os.path.join(out, METRICS)
    if note:
        say(f"embrl: note: {note}")
    state, step = _start(plan, sharding, say)
    say(
        f"embrl train: {config.method} on {run.env}, {run.seeds} seed(s) on {len(devices_)} device(s), outer steps "
        f"{step} -> {config.num_outer_steps} in chunks of {run.checkpoint_every}; run folder {out}"
    )
    chunks = {}
    donate = () if devices_[0].platform == "cpu" else (0,)  # the CPU backend cannot donate buffers
    progress = Progress(config.num_outer_steps, step, enabled=main)
    start_time = last_plot = time.perf_counter()
    try:
        while step < config.num_outer_steps:
            length = min(run.checkpoint_every, config.num_outer_steps - step)
            if length not in chunks:
                body = jax.vmap(lambda s, n=length: plan.train.chunk(s, n))
                chunks[length] = jax.jit(body, in_shardings=sharding, out_shardings=sharding, donate_argnums=donate)
            state, chunk_metrics = chunks[length](state)
            host = to_host(chunk_metrics)
            checkpoint.save(ckpt_dir, step + length, state, overwrite=True)  # the state first, then its rows
            if main:
                append_metrics(metrics, metric_rows(config.method, step + 1, host))
            step += length
            if keep and main:  # after the rows: until then the previous checkpoint is the one to resume
                checkpoint.prune(ckpt_dir, keep)
            progress.update(step, float(np.mean(host.eval_return[:, -1])))
            if main and time.perf_counter() - last_plot > 60:
                plot_runs([out], os.path.join(out, CURVE))
                last_plot = time.perf_counter()
    except KeyboardInterrupt:
        progress.close()
        say(f"embrl: interrupted after outer step {step}; continue with: embrl train --resume {out}")
        return 130
    progress.close()
    if main:
        plot_runs([out], os.path.join(out, CURVE))
        if combined:
            plot_runs(expand_runs([combined]), os.path.join(combined, CURVE))
        curve = load_curve(out)
        print(
            f"embrl train: {config.method} on {run.env}: eval return {describe(curve.returns[:, -1])} after {step} "
            f"outer steps, {int(curve.env_steps[-1])} env steps per seed, {time.perf_counter() - start_time:.0f} s; "
            f"run folder {out}",
            flush=True,
        )
    return 0
