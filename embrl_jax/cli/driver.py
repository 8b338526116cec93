"""The checkpointed driver: ``execute`` trains a checked ``Plan`` in jit-compiled chunks, checkpointing after each.

The seed axis is sharded over the devices (``seed_sharding``), a progress
bar shows the latest evaluation return and an ETA, and ``restore_state``
reads a run's checkpoint back. ``plans`` resolves flags and folders into
plans; nothing is written for a plan before ``execute``.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import sys
import tempfile
import time
import typing

from embrl_jax.cli.plots import load_curve, plot_runs
from embrl_jax.cli.runs import (
    CHECKPOINTS,
    CURVE,
    METRICS,
    Run,
    RunError,
    append_metrics,
    expand_runs,
    make_out,
    metric_rows,
    run_created,
    start_metrics,
    truncate_metrics,
    write_run,
)
from embrl_jax.stats import describe

# -------------------------------------------------------------------- progress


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


def fault_warning(metrics, first_step: int) -> str | None:
    """The warning for a chunk's host-side ``Metrics`` (fields ``(S, K)``) with dropped or gated data, else None."""
    import numpy as np

    dropped, gated = np.asarray(metrics.num_dropped), np.asarray(metrics.num_gated)
    hit = np.any((dropped > 0) | (gated > 0), axis=0)
    if not hit.any():
        return None
    return (
        f"embrl: warning: model learning left out {int(dropped.sum())} non-finite batch trajectories and gated "
        f"{int(gated.sum())} outlying observations in outer steps {first_step + int(np.argmax(hit))}-"
        f"{first_step + len(hit) - 1} (all seeds); metrics.csv's num_dropped and num_gated record every outer step, "
        "this warning is not repeated"
    )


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
    warned = False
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
                warning = None if warned else fault_warning(host, step + 1)
                warned = warned or warning is not None
                if warning:
                    say(warning)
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
