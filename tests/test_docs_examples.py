"""The examples of README.md and of the documentation's pages run (``tests/markdown_examples.py`` says which blocks and how).

Apart from the site's build so that the two, each minutes long on 2 CPU
cores, can run on different pytest-xdist workers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.compiling import OPTIMIZED_XLA_FLAGS, QUICK_XLA_FLAGS
from tests.markdown_examples import EXAMPLES, ROOT, RUNNER

# Seconds a page's examples may take; the guides' take under a minute on 2 CPU cores.
EXAMPLES_LIMIT = 600
# Pages whose examples spend their time running, not compiling: they compile at optimized_jit's level,
# not with the suite's quick settings (tests/compiling.py). The README's loop (the default P-EMBRL, one
# outer step, two seeds) compiled and ran in 43 s of CPU at that level, 67 s with XLA's defaults and
# 93 s with the quick settings, one after the other on a busy 2-core machine.
EXECUTION_BOUND = ("README.md",)


# The examples and the site build take minutes on 2 CPU cores (compiling, training, Sphinx): the full
# suite runs them, the fast tier (-m "not slow") does not.
@pytest.mark.slow
# The training guide first: its two-seed loop is the program tests/test_train.py's vmapped test
# compiles, which then loads from the session's compilation cache (21 s against 7 s when measured).
@pytest.mark.parametrize("page", sorted(EXAMPLES, key=lambda page: (page != "docs/guides/training.md", page)))
def test_examples_run(page):
    blocks = [(b.path, b.line, b.code) for b in EXAMPLES[page]]
    # The session's compilation cache (tests/conftest.py): a program an earlier test or page compiled loads.
    env = {**os.environ, "MPLBACKEND": "Agg", "JAX_COMPILATION_CACHE_DIR": os.environ["EMBRL_JAX_COMPILATION_CACHE"]}
    if page in EXECUTION_BOUND:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "").replace(QUICK_XLA_FLAGS, "") + " " + OPTIMIZED_XLA_FLAGS).strip()
    try:
        done = subprocess.run(
            [sys.executable, "-c", RUNNER], input=json.dumps(blocks), cwd=ROOT, env=env,
            capture_output=True, text=True, timeout=EXAMPLES_LIMIT,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"the examples of {page} ran over {EXAMPLES_LIMIT} s: keep them tiny")
    assert done.returncode == 0, f"an example of {page} failed:\n{done.stderr[-4000:]}"
