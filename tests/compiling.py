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
identification, PPO learning) compile with ``optimized_jit``, an optimizing
level for that one program (``_OPTIMIZED_LEVEL``): with the quick
settings they ran markedly slower (the PPO learning test 43 s against 34 s;
30 model-learning steps of ROR 27 s against 4-7 s). A long loop is not always execution-bound: the
occluded cart-pole's prior-assisted EM test took 36 s at the quick level
against 67 s with ``optimized_jit``, the glitched-batch EK-EMBRL test 41 s
against 57 s (``-n0``, one at a time), so measure both before choosing.

That level is XLA's optimizing backend at level 1 with the older fusion
emitters and LLVM's code generation in one piece, not XLA's defaults (level
3, the new emitters, 32 parts): it runs nearly as fast and compiles in about
half the time. The README's loop (the default P-EMBRL, one outer step, two
seeds; CPU seconds of one process on a busy 2-core machine) compiled in 52.1 s
and ran in 14.5 s with XLA's defaults, 35.2 s and 12.9 s at level 1, 29.4 s
and 13.7 s with this level, 8.9 s and 83.8 s with the quick settings. The 130
tests that compile with ``optimized_jit`` (and the README's page) took 1,047
worker-seconds against 1,275 with the defaults at level 2 (the same busy
machine, ``benchmarks.suite_profile``). The programs compute the same
functions; their last digits differ from level to level, so a measured value
quoted in a test's comment says at which level it was measured.
"""

import jax

QUICK_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
    " --xla_cpu_opt_preset=FAST_COMPILE --xla_cpu_parallel_codegen_split_count=1"
)
# The optimizing level of optimized_jit and of the pages that run the README's loop (above).
_OPTIMIZED_LEVEL = {
    "xla_backend_optimization_level": 1,
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_opt_preset": "CPU_OPT_PRESET_DEFAULT",
    "xla_cpu_parallel_codegen_split_count": 1,
}
# The same level as XLA_FLAGS, for a subprocess (tests/test_docs_examples.py's execution-bound pages).
OPTIMIZED_XLA_FLAGS = (
    "--xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"
    " --xla_cpu_parallel_codegen_split_count=1"
)


def optimized_jit(fun, **kwargs):
    """``jax.jit(fun, **kwargs)`` compiled at the optimizing level ``_OPTIMIZED_LEVEL``."""
    return jax.jit(fun, compiler_options=_OPTIMIZED_LEVEL, **kwargs)
