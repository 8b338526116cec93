"""From command-line flags and run folders to checked plans (``driver.Plan``).

Resolving reads only: bad input (an unknown task or method, an invalid
setting, a folder that already holds a run or cannot be written, a resume
whose flags conflict with config.json) is a ``RunError`` before anything is
compiled or written.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import re
import typing

from embrl_jax.cli import driver, flags, runs
from embrl_jax.cli.runs import RunError


def _flag_hint(message: str) -> str:
    """Appends the flag of the first ``TrainConfig.x`` / ``EMConfig.x`` / ``PPOConfig.x`` a message names."""
    match = re.search(r"\b(TrainConfig|EMConfig|PPOConfig)\.(\w+)", message)
    if not match:
        return message
    prefix = {"TrainConfig": "", "EMConfig": "em-", "PPOConfig": "ppo-"}[match.group(1)]
    return f"{message} (flag --{prefix}{match.group(2).replace('_', '-')})"


def env_kwargs(env_name: str, pairs: list[str] | None) -> dict:
    """``--env-arg NAME=VALUE`` pairs, typed by the task's annotations."""
    types_ = runs.env_field_types(env_name)
    kwargs = {}
    for pair in pairs or []:
        name, sep, text = pair.partition("=")
        if not sep:
            raise RunError(f"--env-arg expects NAME=VALUE, got {pair!r}")
        if name not in types_:
            raise RunError(f"task {env_name!r} has no constant {name!r}; its constants are: {', '.join(types_)}")
        try:
            kwargs[name] = flags.parse_value(text, types_[name])
        except ValueError as err:
            raise RunError(f"--env-arg {name}: {err}") from None
    return kwargs


def resolve_fresh(args):
    """The ``Run``, task and ``Trainer`` that the flags describe (RunError on bad input; nothing compiled)."""
    import envs
    from embrl_jax.config import METHODS, TrainConfig
    from embrl_jax.train import make_trainer

    env_name = args.env or "pendulum"
    if env_name not in envs.names() + envs.brax_names():
        raise RunError(f"unknown task {env_name!r}; known tasks: {', '.join(envs.names() + envs.brax_names())}")
    method = getattr(args, "method", None) or TrainConfig().method
    if method not in METHODS:
        raise RunError(f"unknown method {method!r}; known methods: {', '.join(METHODS)}")
    for name in ("seeds", "checkpoint_every"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise RunError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    kwargs = env_kwargs(env_name, args.env_arg)
    given = {s: getattr(args, s.dest) for s in flags.settings() if hasattr(args, s.dest)}
    try:
        env = envs.make(env_name, **kwargs)
        config = TrainConfig(method=method)
        top = {s.path[0]: v for s, v in given.items() if len(s.path) == 1 and s.path != ("method",)}
        for name in dict.fromkeys(s.path[0] for s in given if len(s.path) == 2):  # em, ppo, dreamer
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
    constants = runs.env_constants(env)
    run = runs.Run(env_name, kwargs, constants, args.seeds or 1, seed, args.checkpoint_every or 1, config)
    return run, env, train


def load_run(directory: str) -> runs.Run:
    """``runs.read_run``, with the config classes' ValueError as a RunError naming the flag."""
    try:
        return runs.read_run(directory)
    except RunError:
        raise
    except ValueError as err:  # the config classes' validation of an edited config.json
        raise RunError(f"{os.path.join(directory, runs.CONFIG)}: {_flag_hint(str(err))}") from None


def rebuild(run: runs.Run):
    """The task and ``Trainer`` of a run read from config.json."""
    from embrl_jax.train import make_trainer

    try:
        env = runs.make_env(run.env, run.env_constants)
        return env, make_trainer(env, run.config)
    except RunError:
        raise
    except ValueError as err:
        raise RunError(f"config.json: {_flag_hint(str(err))}") from None


def given_flags(args, with_method: bool = True) -> list[tuple[str, typing.Any, typing.Any]]:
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
    for s in flags.settings():
        if hasattr(args, s.dest) and (with_method or s.path != ("method",)):
            out.append((s.flag, getattr(args, s.dest), s.path))
    return out


def _check_resume_flags(args, run: runs.Run) -> None:
    """RunError for a setting that differs from the run's config.json (``--num-outer-steps`` may differ)."""
    for flag, value, where in given_flags(args):
        if where == ("num_outer_steps",):
            continue
        if where == "env_arg":
            want = env_kwargs(run.env, value)
            types_ = runs.env_field_types(run.env)
            have = {k: runs.from_json(run.env_constants.get(k), types_[k]) for k in want}
            shown_value, shown_have = value, have
        else:
            want, have = value, run.config
            if isinstance(where, str):
                have = getattr(run, where)
            else:
                for part in where:
                    have = getattr(have, part)
            shown_value, shown_have = flags.format_value(value), flags.format_value(have)
        if want != have:
            raise RunError(f"{flag} {shown_value} conflicts with the run's config.json ({shown_have}); leave it out")


def check_out(out: str, held_by_run: tuple[str, ...] = (runs.CONFIG, runs.METRICS, runs.CHECKPOINTS)) -> None:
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


def default_out(*parts: str) -> str:
    """A new folder name ``runs/<parts>-<time>`` (with ``-2``, ``-3``... if taken)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = os.path.join("runs", "-".join([*parts, stamp]))
    out, i = base, 1
    while os.path.exists(out):
        i += 1
        out = f"{base}-{i}"
    return out


def settings_argv(args) -> list[str]:
    """The run settings of ``args`` as train flags (what compare.json stores)."""
    argv = []
    for flag, value, where in given_flags(args, with_method=False):
        for item in value if where == "env_arg" else [flags.format_value(value)]:
            argv += [flag, item]
    return argv


def operational(args) -> tuple[list, int]:
    """The devices and the number of checkpoints to keep that ``args`` ask for."""
    keep = 3 if getattr(args, "keep_checkpoints", None) is None else args.keep_checkpoints
    if keep < 0:
        raise RunError(f"--keep-checkpoints must be >= 0, got {keep}")
    return driver.devices(getattr(args, "num_devices", None)), keep


def plan_resume(directory: str, args) -> driver.Plan:
    """Reads and checks a run folder and picks the checkpoint to continue from (reads only).

    That is the newest checkpoint metrics.csv has all rows for: a crash
    between saving a checkpoint and appending its rows leaves the rows behind.
    """
    from embrl_jax import checkpoint

    run = load_run(directory)
    _check_resume_flags(args, run)
    outer_steps = getattr(args, "num_outer_steps", None)
    changed = outer_steps is not None and outer_steps != run.config.num_outer_steps
    if changed:
        try:
            run = dataclasses.replace(run, config=dataclasses.replace(run.config, num_outer_steps=outer_steps))
        except ValueError as err:
            raise RunError(_flag_hint(str(err))) from None
    _, train = rebuild(run)
    ckpt_dir, metrics = os.path.join(directory, runs.CHECKPOINTS), os.path.join(directory, runs.METRICS)
    rows = runs.read_metrics(metrics) if os.path.exists(metrics) else []
    done = runs.complete_through(rows, run.seeds)
    found = checkpoint.steps(ckpt_dir)
    if not found:
        if rows:
            raise RunError(f"no checkpoint found in {ckpt_dir}, though metrics.csv records outer steps up to {done}")
        return driver.Plan(directory, run, train, True, None, changed)  # stopped before its first checkpoint
    usable = [step for step in found if step <= done]
    if not usable:
        first = found[0]
        raise RunError(
            f"metrics.csv records outer steps up to {done} only; the first checkpoint in {ckpt_dir} is {first}"
        )
    if usable[-1] > run.config.num_outer_steps:
        raise RunError(f"--num-outer-steps {run.config.num_outer_steps} is below the {usable[-1]} outer steps done")
    return driver.Plan(directory, run, train, True, usable[-1], changed)
