"""How the tests compile: XLA's quick settings, except for the long-running tests.

Most tests run tiny shapes, so their time is XLA:CPU compilation, not
execution: the tiny training loop of ``tests/test_train.py`` compiles in about
31 s and runs in 0.2 s on 2 CPU cores; without LLVM's optimization passes it
compiles in about 20 s. XLA:CPU's MLIR fusion emitters cost more again: with
its older emitters (``--xla_cpu_use_fusion_emitters=false``) a tiny EK-EMBRL
loop on pendulum compiled in 4.7-7.2 s against 12-18 s with them (the same
busy 2-core machine, alternating runs). ``tests/conftest.py`` therefore adds
``QUICK_XLA_FLAGS`` to ``XLA_FLAGS`` for the whole session (and the command's
subprocesses get it too). The programs compute the same functions; only the
generated machine code differs.

The tests whose time is execution (learning thresholds, system
identification, PPO learning) compile with ``optimized_jit``, which restores
XLA's defaults for that one program: with the quick settings they ran markedly
slower (the PPO learning test 43 s against 34 s; 30 model-learning steps of
ROR 27 s against 4-7 s). A long loop is not always execution-bound: the
occluded cart-pole's prior-assisted EM test took 36 s at the quick level
against 67 s with ``optimized_jit``, the glitched-batch EK-EMBRL test 41 s
against 57 s (``-n0``, one at a time), so measure both before choosing.
"""

import jax

QUICK_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
_DEFAULT_LEVEL = {"xla_backend_optimization_level": 2, "xla_cpu_use_fusion_emitters": True}  # XLA's defaults


def optimized_jit(fun, **kwargs):
    """``jax.jit(fun, **kwargs)`` compiled at XLA's default optimization level."""
    return jax.jit(fun, compiler_options=_DEFAULT_LEVEL, **kwargs)
