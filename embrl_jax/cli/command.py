"""The ``embrl`` command line: the parser, the subcommands and ``main`` (documented in ``embrl_jax.cli``)."""

from __future__ import annotations

import argparse
import os
import sys

from embrl_jax import stats
from embrl_jax.cli import driver, flags, plans, plots, runs
from embrl_jax.cli.runs import RunError


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"embrl: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="embrl", description="EMBRL: model-based RL under partial observability.", allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    usage = "embrl train [--env ENV] [--method METHOD] [--seeds N] [--out DIR] [options]\n"
    usage += "       embrl train --resume DIR"
    train = sub.add_parser("train", help="train a policy on a task (several seeds)", usage=usage, allow_abbrev=False)
    train.add_argument("--out", metavar="DIR", help="run folder (default: runs/<env>-<method>-<time>)")
    train.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    flags.add_run_flags(train, with_method=True)
    usage = "embrl compare --methods M1,M2,... [--out DIR] [train options]\n       embrl compare --resume DIR"
    compare = sub.add_parser("compare", help="train several methods alike", usage=usage, allow_abbrev=False)
    compare.add_argument("--methods", help="comma-separated methods, e.g. p-embrl,or,tsr")
    compare.add_argument("--out", metavar="DIR", help="folder of the runs (default: runs/<env>-compare-<time>)")
    compare.add_argument("--resume", metavar="DIR", help="continue (or start) each method's run in DIR")
    flags.add_run_flags(compare, with_method=False)
    plot = sub.add_parser("plot", help="draw learning curves from run folders", allow_abbrev=False)
    plot.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders or compare folders")
    plot.add_argument("--out", metavar="FILE", help="image (default: RUN_DIR/curve.png for one run, else curve.png)")
    ev = sub.add_parser("eval", help="evaluate a run's latest checkpoint on the true system", allow_abbrev=False)
    ev.add_argument("run", metavar="RUN_DIR")
    ev.add_argument("--episodes", type=int, default=32, help="deterministic episodes per seed (default: 32)")
    ev.add_argument("--seed", type=int, default=0, help="PRNG seed of the evaluation episodes (default: 0)")
    ev.add_argument("--num-devices", type=int, metavar="N", help="shard over the first N devices (default: all)")
    ev.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() first (multi-host)")
    flags.add_cache_flag(ev)
    sub.add_parser("envs", help="list the tasks")
    return parser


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
    print(f"on brax (episodes end when the task says; made with brax): {', '.join(envs.brax_names())}")
    return 0


def _train(args) -> int:
    if args.resume:
        if args.out and os.path.abspath(args.out) != os.path.abspath(args.resume):
            raise RunError(f"--out {args.out} and --resume {args.resume} name different folders")
        devices, keep = plans.operational(args)
        plan = plans.plan_resume(args.resume, args)
    else:
        run, _, train = plans.resolve_fresh(args)
        devices, keep = plans.operational(args)
        out = args.out or plans.default_out(run.env, run.config.method)
        plans.check_out(out)
        plan = driver.Plan(out, run, train, False, None, False)
    return driver.execute(plan, devices, keep)


def _compare_methods(args) -> tuple[str, list[str], list[str]]:
    """The compare folder, its methods and the train flags they share (new, or from compare.json)."""
    import json

    from embrl_jax.config import METHODS

    if args.resume:
        given = [flag for flag, _, where in plans.given_flags(args, with_method=False) if where != ("num_outer_steps",)]
        if given or args.methods:
            where = os.path.join(args.resume, runs.COMPARE)
            first = (given or ["--methods"])[0]
            raise RunError(f"compare --resume takes no run settings ({first}); they are in {where}")
        try:
            with open(os.path.join(args.resume, runs.COMPARE)) as f:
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
    out = args.out or plans.default_out(args.env or "pendulum", "compare")
    plans.check_out(out, (runs.COMPARE, runs.CONFIG))
    return out, methods, plans.settings_argv(args)


def _compare(args) -> int:
    import jax

    out, methods, argv = _compare_methods(args)
    devices, keep = plans.operational(args)
    parser, checked = _parser(), []
    for method in methods:  # check every method's run before training any
        sub = os.path.join(out, method)
        if args.resume and os.path.exists(os.path.join(sub, runs.CONFIG)):
            sub_args = parser.parse_args(["train", "--resume", sub])
            if hasattr(args, "num_outer_steps"):
                sub_args.num_outer_steps = args.num_outer_steps
            checked.append(plans.plan_resume(sub, sub_args))
            continue
        sub_args = parser.parse_args(["train", *argv, "--method", method, "--out", sub])
        if hasattr(args, "num_outer_steps"):
            sub_args.num_outer_steps = args.num_outer_steps
        run, _, train = plans.resolve_fresh(sub_args)
        plans.check_out(sub)
        checked.append(driver.Plan(sub, run, train, False, None, False))
    if not args.resume:
        driver.barrier("embrl:compare-checked")
        if jax.process_index() == 0:
            runs.make_out(out)
            runs.write_json(os.path.join(out, runs.COMPARE), {"methods": methods, "train_args": argv})
    for plan in checked:
        code = driver.execute(plan, devices, keep, combined=out)
        if code:
            return code
    return 0


def _plot(args) -> int:
    out = args.out or (os.path.join(args.runs[0], runs.CURVE) if len(args.runs) == 1 else runs.CURVE)
    count = plots.plot_runs(runs.expand_runs(args.runs), out)
    print(f"embrl plot: {count} curve(s) -> {out}")
    return 0


def _evaluate(args) -> int:
    import jax
    import numpy as np

    if args.episodes <= 0:
        raise RunError(f"--episodes must be positive, got {args.episodes}")
    run = plans.load_run(args.run)
    _, train = plans.rebuild(run)
    sharding, note = driver.seed_sharding(run.seeds, plans.operational(args)[0])
    main = jax.process_index() == 0
    if note and main:
        print(f"embrl: note: {note}", file=sys.stderr)
    state, step = driver.restore_state(args.run, run, train, sharding)
    episodes, seed, seeds = args.episodes, args.seed, run.seeds

    def evaluate(state):
        keys = jax.random.split(jax.random.key(seed), seeds)
        return jax.vmap(lambda key, s: train.evaluate(key, s, episodes))(keys, state)

    returns, errors = driver.to_host(jax.jit(evaluate, out_shardings=sharding)(state))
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


CACHE_VARIABLE = "EMBRL_JAX_COMPILATION_CACHE"


def default_cache_dir() -> str:
    """``$EMBRL_JAX_COMPILATION_CACHE``, else ``embrl_jax/jax`` under ``$XDG_CACHE_HOME`` or ``~/.cache``."""
    if os.environ.get(CACHE_VARIABLE):
        return os.environ[CACHE_VARIABLE]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "embrl_jax", "jax")


def enable_compilation_cache(directory: str | None = None) -> str | None:
    """Turns on JAX's persistent compilation cache in ``directory``; returns the folder in use, or None.

    A second run of the same program (same task, method, settings, seed
    count and JAX version) then loads XLA's executable instead of compiling
    it again; tracing and lowering still run. ``directory`` None is
    ``default_cache_dir()``; ``"none"`` leaves the cache off. A cache that
    JAX was already given (``JAX_COMPILATION_CACHE_DIR`` or
    ``jax.config.update("jax_compilation_cache_dir", ...)``) is kept. A
    folder that cannot be created leaves the cache off with a note on stderr:
    the cache only saves time, a run never depends on it.
    """
    import jax

    directory = default_cache_dir() if directory is None else directory
    if directory.strip().lower() in ("none", ""):
        return None
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as err:
        print(f"embrl: note: compilation cache off ({directory}: {err.strerror})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    return directory


def main(argv=None) -> int:
    """Runs the command line ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    from embrl_jax.checkpoint import CheckpointError

    args = _parser().parse_args(argv)
    try:
        if getattr(args, "distributed", False):
            _initialize_distributed()
        if args.command in ("train", "compare", "eval"):
            enable_compilation_cache(args.compilation_cache)
        if args.command == "envs":
            return _envs()
        if args.command == "plot":
            return _plot(args)
        if args.command == "eval":
            return _evaluate(args)
        return _train(args) if args.command == "train" else _compare(args)
    except (RunError, CheckpointError) as err:
        return _fail(str(err))
