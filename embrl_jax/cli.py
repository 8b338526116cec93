"""The ``embrl`` command: train, compare, plot and evaluate EMBRL runs.

    embrl train [--env pendulum] [--method p-embrl] [--seeds 1] [--seed 0] [--out DIR]
                [--env-arg NAME=VALUE]... [--checkpoint-every 1] [--<setting> VALUE]...
    embrl train --resume DIR [--num-outer-steps N]
    embrl compare --methods p-embrl,or,tsr [train options] [--out DIR]  |  --resume DIR
    embrl plot RUN_DIR... [--out FILE]
    embrl eval RUN_DIR [--episodes 32] [--seed 0]
    embrl envs

``train`` runs Algorithm 1 (``embrl_jax.train.make_trainer``) for all seeds in
one ``jax.vmap``, the seed axis sharded over every device (replicated when
the seed count does not divide the device count), in jit-compiled chunks of
``--checkpoint-every`` outer steps. Every ``TrainConfig`` field is a flag
(``--batch-size``), the nested ``EMConfig`` and ``PPOConfig`` fields too
(``--em-hidden 32,32``, ``--em-gate-updates false``, ``--em-gate-steps
none``, ``--ppo-num-updates 5``); ``--outer-steps`` is ``--num-outer-steps``.
The run folder (default ``runs/<env>-<method>-<time>``) receives
``config.json``, ``metrics.csv``, ``checkpoints/`` and ``curve.png`` (see
``embrl_jax._runs``). After each chunk the checkpoint is saved first, then
the chunk's metrics rows are appended, so ``--resume DIR`` after a crash
continues from the last checkpoint that metrics.csv has caught up with and
gives the same metrics.csv as an uninterrupted run. With ``--resume`` only
``--num-outer-steps`` may change (to extend or shorten the run; the chunks
after the old end then follow the new schedule); other settings must be left
out or equal config.json's. ``compare`` trains one run folder per method
under DIR/<method>/ and draws DIR/curve.png; ``plot`` redraws curves from
run folders; ``eval`` restores a run's latest checkpoint and evaluates its
deterministic policy through its filter on the true system.

Bad input (an unknown task, method or flag, an invalid setting, a folder
that already holds a run or cannot be written, a missing, corrupt or
mismatched checkpoint) exits with code 2 and a one-line message, before any
compilation and without changing the folder.

Several hosts: start the same command on every host with ``--distributed``
and an ``--out`` on a file system all hosts share. Before anything else it
calls ``jax.distributed.initialize()``, which finds the cluster by itself
under SLURM, Open MPI, Kubernetes or on Cloud TPU; elsewhere set
``JAX_COORDINATOR_ADDRESS`` (read by JAX) and ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID`` (read by this command)::

    srun --nodes 2 --ntasks-per-node 1 embrl train --distributed --seeds 16 --out /nfs/runs/pendulum
    # or, on each host i of 2:
    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=$i \\
        embrl train --distributed --seeds 16 --out /nfs/runs/pendulum

The seeds are sharded over the devices of all hosts; every process writes its
shards of each checkpoint (orbax), and only process 0 writes config.json,
metrics.csv, curve.png and the progress bar.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import inspect
import os
import re
import sys
import typing

from embrl_jax import _runs, stats
from embrl_jax._runs import RunError


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"embrl: error: {message}\n")


class Setting(typing.NamedTuple):
    """A ``TrainConfig`` field and its flag."""

    path: tuple[str, ...]  # ("batch_size",) or ("em", "hidden")
    flag: str  # --batch-size, --em-hidden
    dest: str  # batch_size, em_hidden
    hint: typing.Any  # the field's type annotation
    default: typing.Any  # its value in TrainConfig()


def settings() -> list[Setting]:
    """One flag per field of ``TrainConfig`` and of its nested config dataclasses, generated from the classes."""
    from embrl_jax.train import TrainConfig

    base, out = TrainConfig(), []
    for field in dataclasses.fields(TrainConfig):
        hint = typing.get_type_hints(TrainConfig)[field.name]
        if not dataclasses.is_dataclass(hint):
            flag = "--" + field.name.replace("_", "-")
            out.append(Setting((field.name,), flag, field.name, hint, getattr(base, field.name)))
            continue
        inner_hints = typing.get_type_hints(hint)
        for inner in dataclasses.fields(hint):
            dest = f"{field.name}_{inner.name}"
            default = getattr(getattr(base, field.name), inner.name)
            flag, hint_ = "--" + dest.replace("_", "-"), inner_hints[inner.name]
            out.append(Setting((field.name, inner.name), flag, dest, hint_, default))
    for s in out:
        if not _runs.supported(s.hint):
            raise TypeError(f"TrainConfig setting {'.'.join(s.path)} has a type the command cannot parse: {s.hint}")
    return out


def _field_docs(cls) -> dict[str, str]:
    """First sentence of each field's description (from the docstring's ``Attributes:`` or an inline comment)."""
    docs: dict[str, str] = {}
    doc = inspect.getdoc(cls) or ""
    current: list[str] = []
    for line in doc.split("Attributes:", 1)[1].splitlines() if "Attributes:" in doc else []:
        match = re.match(r"^  (\w+(?:, \w+)*): (.*)$", line)
        if match:
            current = match.group(1).split(", ")
            docs.update({n: match.group(2) for n in current})
        elif line.startswith("    ") and current:
            docs.update({n: docs[n] + " " + line.strip() for n in current})
        elif line.strip():
            break
    try:
        for match in re.finditer(r"^\s+(\w+): [^=\n]+=[^#\n]+#\s*(.+)$", inspect.getsource(cls), re.M):
            docs.setdefault(match.group(1), match.group(2))
    except (OSError, TypeError):  # no source (e.g. a frozen install): plain help
        pass
    return {k: re.split(r"(?<=\w)[.;:] ", v, maxsplit=1)[0].rstrip(".").replace("``", "") for k, v in docs.items()}


def _typed(hint):
    def convert(text):
        try:
            return _runs.parse_value(text, hint)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return convert


def type_name(hint) -> str:
    """A flag's metavar, from the field's annotation.

    >>> type_name(int), type_name(tuple[int, ...]), type_name(tuple[float, float]), type_name(int | None)
    ('INT', 'INT,...', 'FLOAT,FLOAT', 'INT|none')
    """
    inner = _runs._optional_inner(hint)
    if inner is not None:
        return f"{type_name(inner)}|none"
    items = _runs._tuple_items(hint)
    if items is not None:
        each, fixed = items
        return f"{type_name(each)},..." if fixed is None else ",".join(type_name(h) for h in fixed)
    return getattr(hint, "__name__", str(hint)).upper()


def _add_run_flags(parser: argparse.ArgumentParser, with_method: bool) -> None:
    from embrl_jax.train import TrainConfig

    run = parser.add_argument_group("run")
    run.add_argument("--env", help="task name, see `embrl envs` (default: pendulum)")
    run.add_argument("--env-arg", action="append", metavar="NAME=VALUE", help="set a task constant (repeatable)")
    run.add_argument("--seeds", type=int, help="number of seeds, vmapped and sharded over devices (default: 1)")
    run.add_argument("--seed", type=int, help="base PRNG seed; seed i runs split(key(seed), seeds)[i] (default: 0)")
    run.add_argument("--checkpoint-every", type=int, metavar="K", help="outer steps per jitted chunk (default: 1)")
    run.add_argument("--keep-checkpoints", type=int, metavar="N", help="checkpoints kept, 0: all (default: 3)")
    run.add_argument("--num-devices", type=int, metavar="N", help="shard over the first N devices (default: all)")
    run.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first (multi-host)")
    nested = {f.name: hint for f in dataclasses.fields(TrainConfig)
              if dataclasses.is_dataclass(hint := typing.get_type_hints(TrainConfig)[f.name])}
    docs = {"": _field_docs(TrainConfig), **{name: _field_docs(cls) for name, cls in nested.items()}}
    groups = {"": parser.add_argument_group("TrainConfig")}
    groups.update({name: parser.add_argument_group(f"{cls.__name__} (--{name}-*)") for name, cls in nested.items()})
    for s in settings():
        if s.path == ("method",) and not with_method:
            continue
        prefix = s.path[0] if len(s.path) == 2 else ""
        text = "set by --method" if s.path == ("em", "estimator") else docs[prefix].get(s.path[-1], s.path[-1])
        flags = [s.flag, "--outer-steps"] if s.path == ("num_outer_steps",) else [s.flag]
        text = f"{text} (default: {_runs.format_value(s.default)})".replace("%", "%%")
        groups[prefix].add_argument(*flags, dest=s.dest, type=_typed(s.hint), metavar=type_name(s.hint), help=text)


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="embrl", description="EMBRL: model-based RL under partial observability.", allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    usage = "embrl train [--env ENV] [--method METHOD] [--seeds N] [--out DIR] [options]\n"
    usage += "       embrl train --resume DIR"
    train = sub.add_parser("train", help="train a policy on a task (several seeds)", usage=usage, allow_abbrev=False)
    train.add_argument("--out", metavar="DIR", help="run folder (default: runs/<env>-<method>-<time>)")
    train.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    _add_run_flags(train, with_method=True)
    usage = "embrl compare --methods M1,M2,... [--out DIR] [train options]\n       embrl compare --resume DIR"
    compare = sub.add_parser("compare", help="train several methods alike", usage=usage, allow_abbrev=False)
    compare.add_argument("--methods", help="comma-separated methods, e.g. p-embrl,or,tsr")
    compare.add_argument("--out", metavar="DIR", help="folder of the runs (default: runs/<env>-compare-<time>)")
    compare.add_argument("--resume", metavar="DIR", help="continue (or start) each method's run in DIR")
    _add_run_flags(compare, with_method=False)
    plot = sub.add_parser("plot", help="draw learning curves from run folders", allow_abbrev=False)
    plot.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders or compare folders")
    plot.add_argument("--out", metavar="FILE", help="image (default: RUN_DIR/curve.png for one run, else curve.png)")
    ev = sub.add_parser("eval", help="evaluate a run's latest checkpoint on the true system", allow_abbrev=False)
    ev.add_argument("run", metavar="RUN_DIR")
    ev.add_argument("--episodes", type=int, default=32, help="deterministic episodes per seed (default: 32)")
    ev.add_argument("--seed", type=int, default=0, help="PRNG seed of the evaluation episodes (default: 0)")
    ev.add_argument("--num-devices", type=int, metavar="N", help="shard over the first N devices (default: all)")
    ev.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first (multi-host)")
    sub.add_parser("envs", help="list the tasks")
    return parser


# ------------------------------------------------------------ resolving runs


def _flag_hint(message: str) -> str:
    """Appends the flag of the first ``TrainConfig.x`` / ``EMConfig.x`` / ``PPOConfig.x`` a message names."""
    match = re.search(r"\b(TrainConfig|EMConfig|PPOConfig)\.(\w+)", message)
    if not match:
        return message
    prefix = {"TrainConfig": "", "EMConfig": "em-", "PPOConfig": "ppo-"}[match.group(1)]
    return f"{message} (flag --{prefix}{match.group(2).replace('_', '-')})"


def _env_kwargs(env_name: str, pairs: list[str] | None) -> dict:
    """``--env-arg NAME=VALUE`` pairs, typed by the task's annotations."""
    types_ = _runs.env_field_types(env_name)
    kwargs = {}
    for pair in pairs or []:
        name, sep, text = pair.partition("=")
        if not sep:
            raise RunError(f"--env-arg expects NAME=VALUE, got {pair!r}")
        if name not in types_:
            raise RunError(f"task {env_name!r} has no constant {name!r}; its constants are: {', '.join(types_)}")
        try:
            kwargs[name] = _runs.parse_value(text, types_[name])
        except ValueError as err:
            raise RunError(f"--env-arg {name}: {err}") from None
    return kwargs


def _resolve_fresh(args):
    """The ``Run``, task and ``Trainer`` that the flags describe (RunError on bad input; nothing compiled)."""
    import envs
    from embrl_jax.train import METHODS, TrainConfig, make_trainer

    env_name = args.env or "pendulum"
    if env_name not in envs.names():
        raise RunError(f"unknown task {env_name!r}; known tasks: {', '.join(envs.names())}")
    method = getattr(args, "method", None) or TrainConfig().method
    if method not in METHODS:
        raise RunError(f"unknown method {method!r}; known methods: {', '.join(METHODS)}")
    for name in ("seeds", "checkpoint_every"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise RunError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    kwargs = _env_kwargs(env_name, args.env_arg)
    given = {s: getattr(args, s.dest) for s in settings() if getattr(args, s.dest, None) is not None}
    try:
        env = envs.make(env_name, **kwargs)
        config = TrainConfig(method=method)
        top = {s.path[0]: v for s, v in given.items() if len(s.path) == 1 and s.path != ("method",)}
        for name in ("em", "ppo"):
            inner = {s.path[1]: v for s, v in given.items() if s.path[0] == name and len(s.path) == 2}
            if inner:
                top[name] = dataclasses.replace(getattr(config, name), **inner)
        config = dataclasses.replace(config, **top)
        estimator = next((v for s, v in given.items() if s.path == ("em", "estimator")), None)
        if estimator is not None and estimator != config.em_config.estimator:
            raise RunError(f"--em-estimator {estimator} contradicts --method {method}, which sets it")
        config = dataclasses.replace(config, em=config.em_config)  # record the estimator the method uses
        train = make_trainer(env, config)
    except RunError:
        raise
    except ValueError as err:
        raise RunError(_flag_hint(str(err))) from None
    seed = 0 if args.seed is None else args.seed
    constants = _runs.env_constants(env)
    run = _runs.Run(env_name, kwargs, constants, args.seeds or 1, seed, args.checkpoint_every or 1, config)
    return run, env, train


def _read_run(directory: str) -> _runs.Run:
    try:
        return _runs.read_run(directory)
    except RunError:
        raise
    except ValueError as err:  # the config classes' validation of an edited config.json
        raise RunError(f"{os.path.join(directory, _runs.CONFIG)}: {_flag_hint(str(err))}") from None


def _rebuild(run: _runs.Run):
    """The task and ``Trainer`` of a run read from config.json."""
    from embrl_jax.train import make_trainer

    try:
        env = _runs.make_env(run.env, run.env_constants)
        return env, make_trainer(env, run.config)
    except RunError:
        raise
    except ValueError as err:
        raise RunError(f"config.json: {_flag_hint(str(err))}") from None


def _given_flags(args, with_method: bool = True) -> list[tuple[str, typing.Any, typing.Any]]:
    """``(flag, value, where)`` of each run setting given on the command line.

    ``where`` is a ``Run`` attribute name, ``"env_arg"``, or a ``Setting.path``.
    """
    out = [
        (f"--{name.replace('_', '-')}", getattr(args, name), name)
        for name in ("env", "seeds", "seed", "checkpoint_every")
        if getattr(args, name, None) is not None
    ]
    if getattr(args, "env_arg", None):
        out.append(("--env-arg", args.env_arg, "env_arg"))
    for s in settings():
        if getattr(args, s.dest, None) is not None and (with_method or s.path != ("method",)):
            out.append((s.flag, getattr(args, s.dest), s.path))
    return out


def _check_resume_flags(args, run: _runs.Run) -> None:
    """RunError for a setting that differs from the run's config.json (``--num-outer-steps`` may differ)."""
    for flag, value, where in _given_flags(args):
        if where == ("num_outer_steps",):
            continue
        if where == "env_arg":
            want = _env_kwargs(run.env, value)
            types_ = _runs.env_field_types(run.env)
            have = {k: _runs._from_json(run.env_constants.get(k), types_[k]) for k in want}
            shown_value, shown_have = value, have
        else:
            want, have = value, run.config
            if isinstance(where, str):
                have = getattr(run, where)
            else:
                for part in where:
                    have = getattr(have, part)
            shown_value, shown_have = _runs.format_value(value), _runs.format_value(have)
        if want != have:
            raise RunError(f"{flag} {shown_value} conflicts with the run's config.json ({shown_have}); leave it out")


def _check_out(out: str, held_by_run: tuple[str, ...] = (_runs.CONFIG, _runs.METRICS, _runs.CHECKPOINTS)) -> None:
    """RunError if ``out`` is not a folder, already holds a run, or cannot be created (reads only)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunError(f"output folder {out} exists and is not a folder")
    held = [name for name in held_by_run if os.path.exists(os.path.join(out, name))]
    if held:
        raise RunError(f"{out} already holds a run ({held[0]}); continue it with --resume {out} or pick another --out")
    parent = out
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if parent and not os.path.isdir(parent):
        raise RunError(f"cannot create output folder {out}: {parent} is a file")
    if not os.access(parent or ".", os.W_OK | os.X_OK):
        if parent == out:
            raise RunError(f"output folder {out} is not writable")
        raise RunError(f"cannot create output folder {out}: {parent or '.'} is not writable")


def _default_out(*parts: str) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = os.path.join("runs", "-".join([*parts, stamp]))
    out, i = base, 1
    while os.path.exists(out):
        i += 1
        out = f"{base}-{i}"
    return out


def _settings_argv(args) -> list[str]:
    """The run settings of ``args`` as train flags (what compare.json stores)."""
    argv = []
    for flag, value, where in _given_flags(args, with_method=False):
        for item in value if where == "env_arg" else [_runs.format_value(value)]:
            argv += [flag, item]
    return argv


def _operational(args) -> tuple[list, int]:
    """The devices and the number of checkpoints to keep that ``args`` ask for."""
    keep = 3 if getattr(args, "keep_checkpoints", None) is None else args.keep_checkpoints
    if keep < 0:
        raise RunError(f"--keep-checkpoints must be >= 0, got {keep}")
    return _runs.devices(getattr(args, "num_devices", None)), keep


def _plan_resume(directory: str, args) -> _runs.Plan:
    """Reads and checks a run folder and picks the checkpoint to continue from (reads only).

    That is the newest checkpoint metrics.csv has all rows for: a crash
    between saving a checkpoint and appending its rows leaves the rows behind.
    """
    from embrl_jax import checkpoint

    run = _read_run(directory)
    _check_resume_flags(args, run)
    changed = args.num_outer_steps is not None and args.num_outer_steps != run.config.num_outer_steps
    if changed:
        try:
            run = dataclasses.replace(run, config=dataclasses.replace(run.config, num_outer_steps=args.num_outer_steps))
        except ValueError as err:
            raise RunError(_flag_hint(str(err))) from None
    _, train = _rebuild(run)
    ckpt_dir, metrics = os.path.join(directory, _runs.CHECKPOINTS), os.path.join(directory, _runs.METRICS)
    rows = _runs.read_metrics(metrics) if os.path.exists(metrics) else []
    done = _runs.complete_through(rows, run.seeds)
    found = checkpoint.steps(ckpt_dir)
    if not found:
        if rows:
            raise RunError(f"no checkpoint found in {ckpt_dir}, though metrics.csv records outer steps up to {done}")
        return _runs.Plan(directory, run, train, True, None, changed)  # stopped before its first checkpoint
    usable = [step for step in found if step <= done]
    if not usable:
        first = found[0]
        raise RunError(
            f"metrics.csv records outer steps up to {done} only; the first checkpoint in {ckpt_dir} is {first}"
        )
    if usable[-1] > run.config.num_outer_steps:
        raise RunError(f"--num-outer-steps {run.config.num_outer_steps} is below the {usable[-1]} outer steps done")
    return _runs.Plan(directory, run, train, True, usable[-1], changed)


# ------------------------------------------------------------------ commands


def _fail(message: str) -> int:
    print(f"embrl: error: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def _envs() -> int:
    import envs

    print(f"{'task':20s} {'state':>5s} {'obs':>5s} {'action':>6s} {'horizon':>7s}  reward known")
    for name in envs.names():
        env = envs.make(name)
        dims = f"{env.state_dim:5d} {env.obs_dim:5d} {env.action_dim:6d} {env.horizon:7d}"
        print(f"{name:20s} {dims}  {env.reward_known}")
    return 0


def _train(args) -> int:
    if args.resume:
        if args.out and os.path.abspath(args.out) != os.path.abspath(args.resume):
            raise RunError(f"--out {args.out} and --resume {args.resume} name different folders")
        devices, keep = _operational(args)
        plan = _plan_resume(args.resume, args)
    else:
        run, _, train = _resolve_fresh(args)
        devices, keep = _operational(args)
        out = args.out or _default_out(run.env, run.config.method)
        _check_out(out)
        plan = _runs.Plan(out, run, train, False, None, False)
    return _runs.execute(plan, devices, keep)


def _compare_methods(args) -> tuple[str, list[str], list[str]]:
    """The compare folder, its methods and the train flags they share (new, or from compare.json)."""
    import json

    from embrl_jax.train import METHODS

    if args.resume:
        given = [flag for flag, _, where in _given_flags(args, with_method=False) if where != ("num_outer_steps",)]
        if given or args.methods:
            where = os.path.join(args.resume, _runs.COMPARE)
            first = (given or ["--methods"])[0]
            raise RunError(f"compare --resume takes no run settings ({first}); they are in {where}")
        try:
            with open(os.path.join(args.resume, _runs.COMPARE)) as f:
                stored = json.load(f)
            return args.resume, list(stored["methods"]), list(stored["train_args"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise RunError(f"{args.resume} is not a compare folder: {err}") from None
    methods = [m.strip() for m in (args.methods or "").split(",") if m.strip()]
    if not methods:
        raise RunError("--methods needs at least one method, e.g. --methods p-embrl,or,tsr")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise RunError(f"unknown method {unknown[0]!r}; known methods: {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        raise RunError(f"--methods lists a method twice: {','.join(methods)}")
    out = args.out or _default_out(args.env or "pendulum", "compare")
    _check_out(out, (_runs.COMPARE, _runs.CONFIG))
    return out, methods, _settings_argv(args)


def _compare(args) -> int:
    import jax

    out, methods, argv = _compare_methods(args)
    devices, keep = _operational(args)
    parser, plans = _parser(), []
    for method in methods:  # check every method's run before training any
        sub = os.path.join(out, method)
        if args.resume and os.path.exists(os.path.join(sub, _runs.CONFIG)):
            sub_args = parser.parse_args(["train", "--resume", sub])
            sub_args.num_outer_steps = args.num_outer_steps
            plans.append(_plan_resume(sub, sub_args))
            continue
        sub_args = parser.parse_args(["train", *argv, "--method", method, "--out", sub])
        if args.num_outer_steps is not None:
            sub_args.num_outer_steps = args.num_outer_steps
        run, _, train = _resolve_fresh(sub_args)
        _check_out(sub)
        plans.append(_runs.Plan(sub, run, train, False, None, False))
    if not args.resume:
        _runs.barrier("embrl:compare-checked")
        if jax.process_index() == 0:
            _runs.make_out(out)
            _runs.write_json(os.path.join(out, _runs.COMPARE), {"methods": methods, "train_args": argv})
    for plan in plans:
        code = _runs.execute(plan, devices, keep, combined=out)
        if code:
            return code
    return 0


def _plot(args) -> int:
    out = args.out or (os.path.join(args.runs[0], _runs.CURVE) if len(args.runs) == 1 else _runs.CURVE)
    count = _runs.plot_runs(_runs.expand_runs(args.runs), out)
    print(f"embrl plot: {count} curve(s) -> {out}")
    return 0


def _evaluate(args) -> int:
    import jax
    import numpy as np

    if args.episodes <= 0:
        raise RunError(f"--episodes must be positive, got {args.episodes}")
    run = _read_run(args.run)
    _, train = _rebuild(run)
    sharding, note = _runs.seed_sharding(run.seeds, _operational(args)[0])
    main = jax.process_index() == 0
    if note and main:
        print(f"embrl: note: {note}", file=sys.stderr)
    state, step = _runs.restore_state(args.run, run, train, sharding)
    episodes, seed, seeds = args.episodes, args.seed, run.seeds

    def evaluate(state):
        keys = jax.random.split(jax.random.key(seed), seeds)
        return jax.vmap(lambda key, s: train.evaluate(key, s, episodes))(keys, state)

    returns, errors = _runs.to_host(jax.jit(evaluate, out_shardings=sharding)(state))
    if main:
        print(f"embrl eval: {run.config.method} on {run.env}, checkpoint of outer step {step}, "
              f"{episodes} episodes per seed")
        print(f"{'seed':>4s} {'return':>10s} {'std':>8s} {'est. err':>9s}")
        for i in range(seeds):
            print(f"{i:4d} {np.mean(returns[i]):10.2f} {np.std(returns[i]):8.2f} {errors[i]:9.4f}")
        print(f"{'all':>4s} {stats.describe(np.mean(returns, axis=1))}")
    return 0


def _initialize_distributed() -> None:
    """``jax.distributed.initialize()``, with ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` if set."""
    import jax

    kwargs = {}
    for name, variable in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        if os.environ.get(variable):
            try:
                kwargs[name] = int(os.environ[variable])
            except ValueError:
                raise RunError(f"{variable} must be an int, got {os.environ[variable]!r}") from None
    jax.distributed.initialize(**kwargs)


def main(argv=None) -> int:
    """Runs the command line ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    from embrl_jax.checkpoint import CheckpointError

    args = _parser().parse_args(argv)
    try:
        if getattr(args, "distributed", False):
            _initialize_distributed()
        if args.command == "envs":
            return _envs()
        if args.command == "plot":
            return _plot(args)
        if args.command == "eval":
            return _evaluate(args)
        return _train(args) if args.command == "train" else _compare(args)
    except (RunError, CheckpointError) as err:
        return _fail(str(err))


if __name__ == "__main__":
    sys.exit(main())
