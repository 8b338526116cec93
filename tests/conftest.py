"""Test configuration: quick compilation, one compilation cache, strict rank promotion, an ``x64`` fixture.

Tests run in float32 by default (the library default); tests that compare
against float64 references request the ``x64`` fixture, which enables 64-bit
types for that test only.

The suite is bound by XLA compilation, not by running (a tiny training loop
compiles in about 30 s on 2 CPU cores and runs in 0.2 s). XLA's backend
optimizations are off for the session, except where a test asks for them
(``tests/compiling.py``). Several modules build the same program from
separate closures (``jax.jit``'s in-memory cache keys on the function object,
so each would compile it again); one persistent compilation cache per
session, in a fresh temporary folder, lets the second build load the first
one's executable. It starts empty, so no result depends
on an earlier run. The pytest-xdist workers (``-n`` in pyproject.toml) inherit
the folder from the controlling process through ``_CACHE_VARIABLE``.
"""

import os
import tempfile

from tests.compiling import QUICK_XLA_FLAGS

# Before any backend exists: XLA reads XLA_FLAGS once, when it starts.
if QUICK_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + QUICK_XLA_FLAGS).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

_CACHE_VARIABLE = "EMBRL_JAX_TEST_COMPILATION_CACHE"
if _CACHE_VARIABLE not in os.environ:
    _CACHE = tempfile.TemporaryDirectory(prefix="embrl-jax-test-cache-")  # removed when the session ends
    os.environ[_CACHE_VARIABLE] = _CACHE.name
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VARIABLE])
# The ``embrl`` command run in subprocesses uses the session's cache too, not the user's.
os.environ["EMBRL_JAX_COMPILATION_CACHE"] = os.environ[_CACHE_VARIABLE]
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


# Files that take longest, started first: with ``--dist loadfile`` each file
# runs on one worker, and a long file that starts last ends the suite last.
# The order is the files' worker-seconds in a profile of the whole suite
# (``python -m benchmarks.suite_profile``, 2 cores, 2 workers), longest first;
# ``--no-loadscope-reorder`` (pyproject.toml) keeps it: by default pytest-xdist
# (3.5 and later) queues the files by their number of tests instead, which
# started the one-test ``test_learning.py`` (81 s) among the last.
_LONG_FIRST = (
    "tests/test_docs_examples.py",  # not from the profile: the pages' examples, minutes in one file
    "tests/test_faults.py",
    "tests/learners/test_learners.py",
    # Not in that profile: about 100 s in one process on a busy 2-core machine (the site's build and
    # the guides' examples, the README's not counted).
    "tests/test_docs.py",
    "tests/cli/test_cli.py",
    "tests/learners/test_ror.py",
    "tests/em/test_em.py",
    "tests/learners/test_learning.py",
    "tests/em/test_em_tasks.py",
    "tests/em/test_em_tasks_cartpole.py",
    "tests/test_offline.py",
    "tests/em/test_em_gate.py",
    "tests/test_train.py",
    "tests/filters/test_particle.py",
    "tests/test_ppo.py",
    "tests/em/test_em_tasks_diff_drive.py",
    "tests/learners/test_learning_or.py",
    "tests/test_checkpoint.py",
    "tests/dreamer/test_trainer.py",
    "tests/dreamer/test_world_model.py",
    "tests/filters/test_outliers.py",
    "tests/em/test_em_particle.py",
    "tests/em/test_em_options.py",
    "tests/test_reproduce.py",
)


def pytest_collection_modifyitems(items):
    rank = {path: i for i, path in enumerate(_LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable: the rest keep their order
