"""The ``embrl`` command: train, compare, plot and evaluate EMBRL runs.

Usage::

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
``embrl_jax.cli.runs``). After each chunk the checkpoint is saved first, then
the chunk's metrics rows are appended, so ``--resume DIR`` after a crash
continues from the last checkpoint that metrics.csv has caught up with and
gives the same metrics.csv as an uninterrupted run. With ``--resume`` only
``--num-outer-steps`` may change (to extend or shorten the run; the chunks
after the old end then follow the new schedule); other settings must be left
out or equal config.json's. ``compare`` trains one run folder per method
under DIR/<method>/ and draws DIR/curve.png; ``plot`` redraws curves from
run folders; ``eval`` restores a run's latest checkpoint and evaluates its
deterministic policy through its filter on the true system.

Compilation is most of a short run's time (the default ``embrl train``
compiles for tens of seconds on a 2-core CPU). ``train``, ``compare`` and
``eval`` turn on JAX's persistent compilation cache, so a second run of the
same program loads the compiled executable instead: in
``--compilation-cache DIR`` (default ``$EMBRL_JAX_COMPILATION_CACHE``, else
``embrl_jax/jax`` under ``$XDG_CACHE_HOME`` or ``~/.cache``; ``none`` turns
it off; a cache JAX was already given is kept). Library users get the same
with ``jax.config.update("jax_compilation_cache_dir", DIR)`` before their
first ``jit``. ``python -m benchmarks.compile`` measures tracing, lowering
and compiling, cold and warm.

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

The package, one module per concept: ``command`` (the parser, the
subcommands, ``main``), ``flags`` (one flag per setting, typed values),
``plans`` (flags and run folders resolved into checked plans), ``runs`` (the
run folder: config.json, metrics.csv), ``driver`` (the checkpointed chunks,
devices, restore) and ``plots`` (learning curves).
"""

from embrl_jax.cli.command import main

__all__ = ["main"]
