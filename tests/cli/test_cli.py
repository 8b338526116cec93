"""The `embrl` command: flags for every setting, one-line errors with exit code 2, and run folders.

The end-to-end tests run the command in subprocesses (as a user would, and so
that a killed run or a failed orbax restore cannot disturb the test process)
on a tiny TSR configuration of a 10-step pendulum. They share one persistent
compilation cache, so only the first process of each program compiles it, and
compile without XLA's backend optimizations, as the test process does
(``tests/compiling.py``).
"""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import typing

import numpy as np
import pytest

from embrl_jax import checkpoint, cli, em, ppo
from embrl_jax.cli import flags, plans, runs
from embrl_jax.train import TrainConfig
from tests.compiling import QUICK_XLA_FLAGS
from tests.configs import TINY, tiny_argv
from tests.snapshots import snapshot

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
STEPS = 12  # enough outer steps (one ~0.1 s checkpoint each) to kill a run in the middle


RUN = ["--env", "pendulum", "--env-arg", "horizon=10", "--seeds", "8", "--seed", "3", *tiny_argv()]


# ------------------------------------------------------------------ in-process


def test_envs_lists_every_task(capsys):
    import envs

    assert cli.main(["envs"]) == 0
    out = capsys.readouterr().out
    for name in envs.names():
        assert name in out


def _sample(hint, default):
    """A value of type ``hint`` that differs from ``default``."""
    if hint is bool:
        return not default
    if hint is int:
        return default + 3
    if hint is float:
        return default * 2 + 0.25
    if hint is str:
        return default + "-x"
    if typing.get_origin(hint) is tuple:
        return (3, 5) if typing.get_args(hint)[0] is int else (0.25, 1.0, 4.0)
    inner = set(typing.get_args(hint)) - {type(None)}
    if len(inner) == 1 and typing.get_origin(next(iter(inner))) is tuple:  # an optional tuple
        return _sample(next(iter(inner)), None) if default is None else None
    assert inner in ({int}, {float}) and type(None) in typing.get_args(hint), hint
    return (4 if inner == {int} else 2.5) if default is None else None


@pytest.mark.parametrize("cls, prefix", [(TrainConfig, ""), (em.EMConfig, "em-"), (ppo.PPOConfig, "ppo-")])
def test_every_config_field_has_a_typed_flag(cls, prefix):
    parser = cli.command._parser()
    defaults = {TrainConfig: TrainConfig(), em.EMConfig: TrainConfig().em, ppo.PPOConfig: TrainConfig().ppo}[cls]
    for field in dataclasses.fields(cls):
        hint = typing.get_type_hints(cls)[field.name]
        if dataclasses.is_dataclass(hint):
            continue
        value = _sample(hint, getattr(defaults, field.name))
        flag = "--" + prefix + field.name.replace("_", "-")
        args = parser.parse_args(["train", flag, flags.format_value(value)])
        parsed = getattr(args, (prefix + field.name).replace("-", "_"))
        assert parsed == value and type(parsed) is type(value), (flag, parsed, value)


def test_flags_build_the_config_they_name():
    import envs

    args = cli.command._parser().parse_args(["train", "--method", "ek-embrl", "--outer-steps", "3", *tiny_argv()])
    run, env, _ = plans.resolve_fresh(args)
    want = dataclasses.replace(TINY, method="ek-embrl", num_outer_steps=3)
    assert run.config == dataclasses.replace(want, em=want.em_config)
    assert run.config.em.estimator == "ekf" and env == envs.make("pendulum") and run.seeds == 1 and run.seed == 0
    given = ["--em-gate-steps", "none", "--em-gate-updates", "false", "--em-hidden", "32,32"]
    args = cli.command._parser().parse_args(["train", *given])
    config = plans.resolve_fresh(args)[0].config
    assert config.em.gate_steps is None and config.em.gate_updates is False and config.em.hidden == (32, 32)
    # "none" turns off an optional setting whose default is not None.
    assert TrainConfig().em.gate_smoothing_steps is not None and TrainConfig().em.m_step_samples is not None
    args = cli.command._parser().parse_args(["train", "--em-gate-smoothing-steps", "none", "--em-m-step-samples", "none"])
    config = plans.resolve_fresh(args)[0].config
    assert config.em.gate_smoothing_steps is None and config.em.m_step_samples is None


@pytest.fixture
def no_compile(monkeypatch):
    """Fails the test if anything is jit-compiled."""
    import jax

    def refuse(*args, **kwargs):
        raise AssertionError("bad input must be rejected before compiling")

    monkeypatch.setattr(jax, "jit", refuse)


def _one_line_error(capsys, argv, message):
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("embrl: error: ") and captured.err.count("\n") == 1, captured.err
    assert message in captured.err, captured.err
    return captured.err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--env", "nope"], "unknown task 'nope'; known tasks: pendulum"),
        (["train", "--method", "dreamer"], "unknown method 'dreamer'"),
        (["train", "--seeds", "0"], "--seeds must be positive, got 0"),
        (["train", "--checkpoint-every", "0"], "--checkpoint-every must be positive"),
        (["train", "--keep-checkpoints", "-1"], "--keep-checkpoints must be >= 0"),
        (["train", "--num-devices", "99"], "--num-devices must be in 1.."),
        (["train", "--outer-steps", "-1"], "TrainConfig.num_outer_steps must be a positive int, got -1 (flag --num-o"),
        (["train", "--batch-size", "999"], "must not exceed buffer_capacity (128) (flag --batch-size)"),
        (["train", "--em-resampling", "magic"], "EMConfig.resampling must be one of"),
        (["train", "--ppo-gamma", "2"], "PPOConfig.gamma must be a finite number in [0.0, 1.0], got 2.0 (flag --ppo-g"),
        (["train", "--em-estimator", "ekf"], "--em-estimator ekf contradicts --method p-embrl"),
        (["train", "--env-arg", "horizon"], "--env-arg expects NAME=VALUE, got 'horizon'"),
        (["train", "--env-arg", "nope=1"], "task 'pendulum' has no constant 'nope'"),
        (["train", "--env-arg", "horizon=x"], "--env-arg horizon: expected an int, got 'x'"),
        (["train", "--env-arg", "horizon=0"], "horizon"),
        # (OR regresses landmark_nav's encoded detections since ROR came; a task without a prior model is refused)
        (["train", "--env", "pendulum", "--method", "po-1"], "method 'po-1' needs a task with prior models"),
        (["compare", "--methods", "tsr,dreamer"], "unknown method 'dreamer'"),
        (["compare", "--methods", ","], "--methods needs at least one method"),
        (["compare", "--methods", "tsr,tsr"], "--methods lists a method twice"),
        (["eval", "/nonexistent/run"], "no run folder /nonexistent/run"),
        (["plot", "/nonexistent/run"], "/nonexistent/run is not a run folder"),
        (["train", "--resume", "/nonexistent/run"], "no run folder /nonexistent/run"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, no_compile, argv, message):
    _one_line_error(capsys, argv, message)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--bogus"], "unrecognized arguments: --bogus"),
        (["train", "--em-hidden", "8,x"], "argument --em-hidden: expected an int, got 'x'"),
        (["train", "--em-gate-updates", "maybe"], "argument --em-gate-updates: expected true or false, got 'maybe'"),
        (["train", "--outer"], "unrecognized arguments: --outer"),  # no abbreviations
        (["compare", "--method", "tsr"], "unrecognized arguments: --method"),
    ],
)
def test_bad_flags_exit_2_with_one_line(capsys, argv, message):
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("embrl: error: ") and err.count("\n") == 1 and message in err, err


def test_unwritable_or_occupied_output_folders(tmp_path, capsys, no_compile):
    afile = tmp_path / "afile"
    afile.write_text("x")
    message = f"cannot create output folder {afile}/run: {afile} is a file"
    _one_line_error(capsys, ["train", "--out", str(afile / "run")], message)
    _one_line_error(capsys, ["train", "--out", str(afile)], f"output folder {afile} exists and is not a folder")
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "config.json").write_text("{}")
    _one_line_error(capsys, ["train", "--out", str(occupied)], "already holds a run (config.json); continue it with")
    _one_line_error(capsys, ["compare", "--methods", "tsr", "--out", str(occupied)], "already holds a run")
    assert (occupied / "config.json").read_text() == "{}" and afile.read_text() == "x"


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="permissions do not bind root")
def test_read_only_output_folder(tmp_path, capsys, no_compile):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        _one_line_error(capsys, ["train", "--out", str(locked / "run")], "is not writable")
    finally:
        locked.chmod(0o700)


def test_resume_refuses_conflicting_settings(tmp_path, capsys, no_compile):
    import envs

    env = envs.make("pendulum", horizon=10)
    config = dataclasses.replace(TINY, method="tsr")
    run = runs.Run("pendulum", {"horizon": 10}, runs.env_constants(env), 2, 3, 1, config)
    runs.write_run(str(tmp_path), run)
    runs.start_metrics(str(tmp_path / "metrics.csv"))
    before = snapshot(tmp_path)
    resume = ["train", "--resume", str(tmp_path)]
    _one_line_error(capsys, [*resume, "--seeds", "3"], "--seeds 3 conflicts with the run's config.json (2)")
    _one_line_error(capsys, [*resume, "--em-hidden", "16,16"], "--em-hidden 16,16 conflicts with the run's config.json")
    _one_line_error(capsys, [*resume, "--method", "p-embrl"], "--method p-embrl conflicts")
    _one_line_error(capsys, [*resume, "--env-arg", "horizon=20"], "--env-arg ['horizon=20'] conflicts")
    _one_line_error(capsys, [*resume, "--checkpoint-every", "2"], "--checkpoint-every 2 conflicts")
    _one_line_error(capsys, [*resume, "--out", str(tmp_path / "x")], "name different folders")
    message = "compare --resume takes no run settings (--seeds)"
    _one_line_error(capsys, ["compare", "--resume", str(tmp_path), "--seeds", "2"], message)
    assert snapshot(tmp_path) == before


# ------------------------------------------------------------- subprocesses


@pytest.fixture(scope="module")
def sub_env(tmp_path_factory):
    env = dict(os.environ)
    env.update(
        XLA_FLAGS=QUICK_XLA_FLAGS,
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp("jax_cache")),
        # Every program, however quick to compile: the subprocesses repeat each other's small ones
        # (a warm `embrl train` of the tiny run: 12.6 s against 14.4 s with the default 1 s minimum).
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_NUMPY_RANK_PROMOTION="raise",
        PYTHONPATH=ROOT + os.pathsep + env.get("PYTHONPATH", ""),
    )
    return env


def _command(*argv):
    return [sys.executable, "-m", "embrl_jax.cli", *map(str, argv)]


def _embrl(sub_env, *argv, timeout=600):
    return subprocess.run(_command(*argv), capture_output=True, text=True, env=sub_env, cwd=ROOT, timeout=timeout)


def _read(path) -> str:
    with open(path) as f:
        return f.read()


@pytest.fixture(scope="module")
def finished(tmp_path_factory, sub_env):
    """An uninterrupted run of STEPS outer steps (checkpoint every step)."""
    out = tmp_path_factory.mktemp("runs") / "whole"
    done = _embrl(sub_env, "train", *RUN, "--method", "tsr", "--num-outer-steps", STEPS, "--out", out)
    assert done.returncode == 0, done.stderr
    return out, done


@pytest.mark.slow
def test_run_folder(finished):
    from matplotlib import image

    out, done = finished
    assert sorted(os.listdir(out)) == ["checkpoints", "config.json", "curve.png", "metrics.csv"]
    config = json.loads(_read(out / "config.json"))
    assert config["env"] == "pendulum" and config["env_kwargs"] == {"horizon": 10} and config["method"] == "tsr"
    assert config["seeds"] == 8 and config["seed"] == 3 and config["config"]["em"]["hidden"] == [8, 8]
    assert config["env_constants"]["horizon"] == 10 and config["config"]["ppo"]["num_envs"] == TINY.ppo.num_envs
    rows = runs.read_metrics(str(out / "metrics.csv"))
    steps_and_seeds = [(int(r["outer_step"]), int(r["seed"])) for r in rows]
    assert steps_and_seeds == [(k, s) for k in range(1, STEPS + 1) for s in range(8)]
    assert [int(r["env_steps"]) for r in rows[::8]] == [20 * k for k in range(1, STEPS + 1)]
    assert checkpoint.steps(str(out / "checkpoints")) == [STEPS - 2, STEPS - 1, STEPS]  # the newest 3 are kept
    pixels = image.imread(str(out / "curve.png"))
    assert pixels.ndim == 3 and pixels.shape[1] > 500
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)) > 50  # not one flat colour
    assert done.stdout.count("\n") == 1 and "embrl train: tsr on pendulum: eval return" in done.stdout
    assert f"{STEPS}/{STEPS} outer steps" in done.stderr and "ETA" in done.stderr


@pytest.fixture(scope="module")
def killed(finished, tmp_path_factory, sub_env):
    """The finished run's command, killed (SIGKILL) once its first checkpoint exists; ``damaged`` resumes it."""
    out = tmp_path_factory.mktemp("killed") / "run"
    command = _command("train", *RUN, "--method", "tsr", "--num-outer-steps", STEPS, "--out", out)
    proc = subprocess.Popen(command, env=sub_env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        if (checkpoint.latest_step(str(out / "checkpoints")) or 0) >= 1:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    return out, proc.returncode, len(runs.read_metrics(str(out / "metrics.csv")))


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_metrics(finished, killed, damaged):
    out, code, rows_when_killed = killed
    assert code == -signal.SIGKILL, "the run ended before it could be killed"
    assert rows_when_killed < 8 * STEPS
    code, _, err, _ = damaged[2]["killed"]
    assert code == 0, err
    assert _read(out / "metrics.csv") == _read(finished[0] / "metrics.csv")


CALLS_SCRIPT = """
import json, os, sys, tempfile
from embrl_jax import cli
from tests.snapshots import snapshot

results = {}
for name, (argv, watch) in json.loads(sys.argv[1]).items():  # one process: the imports and compilations are shared
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        saved = os.dup(1), os.dup(2)
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        try:
            code = cli.main(argv)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
        out.seek(0)
        err.seek(0)
        results[name] = [code, out.read(), err.read(), snapshot(watch) if watch else None]
print(json.dumps(results))
"""


@pytest.fixture(scope="module")
def damaged(finished, killed, tmp_path_factory, sub_env):
    """Copies of the finished run, each damaged in one way, resumed (or evaluated) by the command.

    The calls share one subprocess (each process costs seconds of imports and
    tracing): before the damaged copies, the killed run's resume and a
    ``compare`` of two methods with its resume (the TSR folder's snapshot
    taken after each); the corrupt checkpoint goes last, so that nothing
    orbax leaves behind can reach another call.
    """
    base = tmp_path_factory.mktemp("damaged")
    cases = {}
    for name in ("eval", "rows_behind", "rows_ahead", "missing", "mismatched", "corrupt"):
        shutil.copytree(finished[0], base / name)
        cases[name] = base / name
    shutil.rmtree(cases["missing"] / "checkpoints")
    for dirpath, _, names in os.walk(cases["corrupt"] / "checkpoints" / f"step_{STEPS}" / "d"):
        for name in names:
            os.truncate(os.path.join(dirpath, name), 100)
    config = json.loads(_read(cases["mismatched"] / "config.json"))
    config["config"]["em"]["hidden"] = [16, 16]
    runs.write_json(str(cases["mismatched"] / "config.json"), config)
    # A crash between saving the last checkpoint and appending its rows, in the middle of a row:
    lines = _read(cases["rows_behind"] / "metrics.csv").splitlines(keepends=True)
    (cases["rows_behind"] / "metrics.csv").write_text("".join(lines[:-2]) + lines[-2][:9])
    # Rows past the newest checkpoint (here: that checkpoint deleted):
    shutil.rmtree(cases["rows_ahead"] / "checkpoints" / f"step_{STEPS}")
    before = {name: snapshot(path) for name, path in cases.items()}
    compared = base / "cmp"
    calls = {
        "killed": (["train", "--resume", str(killed[0])], None),
        "compare": (["compare", "--methods", "tsr,or", *RUN, "--num-outer-steps", "2", "--out", str(compared)], compared / "tsr"),
        "compare_resume": (["compare", "--resume", str(compared)], compared / "tsr"),
    }
    calls.update({name: (["train", "--resume", str(path)], None) for name, path in cases.items()})
    calls["eval"] = (["eval", str(cases["eval"]), "--episodes", "3"], None)
    calls = {name: (argv, watch and str(watch)) for name, (argv, watch) in calls.items()}
    script = tmp_path_factory.mktemp("scripts") / "calls.py"
    script.write_text(textwrap.dedent(CALLS_SCRIPT))
    argv = [sys.executable, str(script), json.dumps(calls)]
    done = subprocess.run(argv, capture_output=True, text=True, env=sub_env, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr
    return cases, before, json.loads(done.stdout.strip().splitlines()[-1]), compared


@pytest.mark.slow
@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", "no checkpoint found in {path}/checkpoints, though metrics.csv records outer steps up to 12"),
        ("corrupt", f"the checkpoint of step {STEPS} in {{path}}/checkpoints is corrupt"),
        ("mismatched", f"checkpoint of step {STEPS} in {{path}}/checkpoints does not match the expected state"),
    ],
)
def test_bad_checkpoints_exit_2_and_change_nothing(damaged, case, message):
    cases, before, results, _ = damaged
    code, out, err, _ = results[case]
    assert code == 2 and out == ""
    assert err.startswith("embrl: error: ") and err.count("\n") == 1, err
    assert message.format(path=cases[case]) in err, err
    assert snapshot(cases[case]) == before[case]


@pytest.mark.slow
@pytest.mark.parametrize("case", ["rows_behind", "rows_ahead"])
def test_resume_reconciles_checkpoints_and_rows(finished, damaged, case):
    cases, _, results, _ = damaged
    code, _, err, _ = results[case]
    assert code == 0, err
    assert _read(cases[case] / "metrics.csv") == _read(finished[0] / "metrics.csv")
    assert checkpoint.steps(str(cases[case] / "checkpoints"))[-1] == STEPS


@pytest.mark.slow
def test_eval_reports_every_seed(damaged):
    results = damaged[2]
    code, out, err, _ = results["eval"]
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == f"embrl eval: tsr on pendulum, checkpoint of outer step {STEPS}, 3 episodes per seed"
    assert [line.split()[0] for line in lines[2:]] == [*map(str, range(8)), "all"]
    returns = [float(line.split()[1]) for line in lines[2:]]
    assert np.mean(returns[:8]) == pytest.approx(returns[8], abs=0.01)
    assert lines[-1].endswith("(mean, 95% t-interval over 8 seeds)")
    # They are the checkpointed policies' returns: the same evaluation here, with the command's keys
    # (split(key(--seed), seeds)), on the state the checkpoint holds.
    import jax

    from embrl_jax.train import make_trainer

    cases = damaged[0]
    run = runs.read_run(str(cases["eval"]))
    trainer = make_trainer(runs.make_env(run.env, run.env_constants), run.config)
    like = jax.vmap(trainer.init)(jax.random.split(jax.random.key(0), run.seeds))
    state = checkpoint.restore(str(cases["eval"] / "checkpoints"), like)
    keys = jax.random.split(jax.random.key(0), run.seeds)
    want = jax.jit(jax.vmap(lambda k, s: trainer.evaluate(k, s, 3)[0]))(keys, state)
    np.testing.assert_allclose(returns[:8], np.mean(np.asarray(want), axis=1), atol=0.006)


@pytest.mark.slow
def test_plot_redraws_several_runs(finished, damaged, tmp_path, capsys):
    from matplotlib import image

    path = tmp_path / "both.png"
    assert cli.main(["plot", str(finished[0]), str(damaged[0]["rows_ahead"]), "--out", str(path)]) == 0
    assert capsys.readouterr().out == f"embrl plot: 2 curve(s) -> {path}\n"
    assert image.imread(str(path)).shape[2] in (3, 4)


@pytest.mark.slow
def test_compare_trains_each_method_and_resumes(damaged):
    from matplotlib import image

    results, out = damaged[2], damaged[3]
    code, _, err, before = results["compare"]
    assert code == 0, err
    assert sorted(os.listdir(out)) == ["compare.json", "curve.png", "or", "tsr"]
    for method in ("tsr", "or"):
        rows = runs.read_metrics(str(out / method / "metrics.csv"))
        assert {r["method"] for r in rows} == {method} and len(rows) == 16
    assert json.loads(_read(out / "or" / "config.json"))["config"]["em"]["hidden"] == [8, 8]
    assert image.imread(str(out / "curve.png")).ndim == 3
    code, _, err, after = results["compare_resume"]
    assert code == 0, err
    assert {k: v for k, v in after.items() if k != "curve.png"} == {k: v for k, v in before.items() if k != "curve.png"}


SHARDING_SCRIPT = """
import json, sys
import jax
from embrl_jax import checkpoint, cli

layouts = []
save = checkpoint.save

def spy(directory, step, state, **kwargs):
    leaves = jax.tree_util.tree_leaves(state)
    layouts.append(sorted({(len(x.sharding.device_set), x.addressable_shards[0].data.shape[0]) for x in leaves}))
    return save(directory, step, state, **kwargs)

checkpoint.save = spy
code = cli.main(["train", *sys.argv[1:]])
print(json.dumps({"devices": jax.device_count(), "code": code, "layouts": layouts}))
"""


@pytest.mark.slow
def test_seeds_shard_over_devices_with_the_same_metrics(finished, tmp_path, sub_env):
    """8 seeds on 4 (virtual CPU) devices, 2 each, give the metrics of the 8 seeds on one device.

    Steps, seeds and env steps must be equal; the float metrics agree to a few
    float32 ulps, not always bit for bit: XLA:CPU may order a reduction's sums
    differently in a process with 4 devices than in one with 1 (seen: one value
    of 16 x 6 off by 1 ulp), so they are compared with rtol 1e-5.
    """
    script = tmp_path / "shard.py"
    script.write_text(textwrap.dedent(SHARDING_SCRIPT))
    out = tmp_path / "sharded"
    argv = [sys.executable, str(script), *RUN, "--method", "tsr", "--num-outer-steps", "2", "--out", str(out)]
    env = dict(sub_env, XLA_FLAGS=QUICK_XLA_FLAGS + " --xla_force_host_platform_device_count=4")
    done = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["devices"] == 4 and report["code"] == 0
    assert report["layouts"] == [[[4, 2]]] * 3  # steps 0, 1, 2: every leaf over 4 devices, 2 seeds per shard
    single = runs.read_metrics(str(finished[0] / "metrics.csv"))[: 2 * 8]
    sharded = runs.read_metrics(str(out / "metrics.csv"))
    exact = ["method", "seed", "outer_step", "env_steps"]
    assert [[r[c] for c in exact] for r in sharded] == [[r[c] for c in exact] for r in single]
    floats = [c for c in runs.metric_columns() if c not in exact]
    values = lambda rows: [[float(r[c]) for c in floats] for r in rows]
    np.testing.assert_allclose(values(sharded), values(single), rtol=1e-5, atol=1e-7)
