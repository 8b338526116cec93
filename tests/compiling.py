"""How the tests compile: XLA's quick settings, except for the long-running tests.

Most tests run tiny shapes, so their time is XLA:CPU compilation, not
execution: the tiny training loop of ``tests/test_train.py`` compiles in about
31 s and runs in 0.2 s on 2 CPU cores; without LLVM's optimization passes it
compiles in about 20 s. XLA:CPU's MLIR fusion emitters cost more again: with
its older emitters (``--xla_cpu_use_fusion_emitters=false``) a tiny EK-EMBRL
loop on pendulum compiled in 4.7-7.2 s against 12-18 s with them (the same
busy 2-core machine, alternating runs). XLA:CPU's fast-compile preset
(``--xla_cpu_opt_preset=FAST_COMPILE``) with LLVM's code generation in one
piece (``--xla_cpu_parallel_codegen_split_count=1``; splitting it, 32 parts by
default, costs CPU time when the workers keep every core busy) cut the
process CPU time of compiling the tiny P-EMBRL loop from 7.2 to 5.5 s and the
ROR loop's from 5.3 to 3.6 s (back to back, the same results to the last
digit), and the fast tier from 195 to 176 s (large compilations 79 -> 55
worker-seconds, small ones 121 -> 107; back to back on a quiet machine).
``tests/conftest.py`` therefore adds
``QUICK_XLA_FLAGS`` to ``XLA_FLAGS`` for the whole session (and the command's
subprocesses get it too). The programs compute the same functions; only the
generated machine code differs.

The tests whose time is execution (learning thresholds, system
identification, PPO learning) compile with ``optimized_jit``, which restores
XLA's defaults (``_DEFAULT_LEVEL``) for that one program: with the quick
settings they ran markedly slower (the PPO learning test 43 s against 34 s;
30 model-learning steps of ROR 27 s against 4-7 s). A long loop is not always execution-bound: the
occluded cart-pole's prior-assisted EM test took 36 s at the quick level
against 67 s with ``optimized_jit``, the glitched-batch EK-EMBRL test 41 s
against 57 s (``-n0``, one at a time), so measure both before choosing.
"""

import jax

QUICK_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
    " --xla_cpu_opt_preset=FAST_COMPILE --xla_cpu_parallel_codegen_split_count=1"
)
# XLA's defaults, except the backend level: XLA's is 3; the timings above were measured at 2.
_DEFAULT_LEVEL = {
    "xla_backend_optimization_level": 2,
    "xla_cpu_use_fusion_emitters": True,
    "xla_cpu_opt_preset": "CPU_OPT_PRESET_DEFAULT",
    "xla_cpu_parallel_codegen_split_count": 32,
}


def optimized_jit(fun, **kwargs):
    """``jax.jit(fun, **kwargs)`` compiled with XLA's optimizations (``_DEFAULT_LEVEL``)."""
    return jax.jit(fun, compiler_options=_DEFAULT_LEVEL, **kwargs)
