"""The ``embrl`` command's persistent compilation cache (``embrl_jax.cli.command.enable_compilation_cache``).

Each case runs in a fresh interpreter: JAX reads the cache folder once, and
this session's own cache (``tests/conftest.py``) must not be disturbed.
"""

import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m "not slow") does not

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_SCRIPT = textwrap.dedent(
    """
    import os, sys
    import jax, jax.numpy as jnp
    from embrl_jax.cli.command import enable_compilation_cache
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    used = enable_compilation_cache(sys.argv[1] if sys.argv[1] != "-" else None)
    print("USED", used)
    jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((3, 3))).block_until_ready()
    """
)


def _run(arg, **env):
    clean = {k: v for k, v in os.environ.items() if k not in ("EMBRL_JAX_COMPILATION_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT, arg], cwd=ROOT, env={**clean, **env}, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.split("USED ")[1].strip(), out.stderr


def test_cache_is_written_where_asked_and_off_with_none(tmp_path):
    folder = tmp_path / "cache"
    used, _ = _run(str(folder))
    assert used == str(folder) and any(folder.iterdir())
    used, _ = _run("none")
    assert used == "None"


def test_default_folder_follows_the_variables_and_keeps_jax_own_setting(tmp_path):
    used, _ = _run("-", XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert used == str(tmp_path / "xdg" / "embrl_jax" / "jax") and any((tmp_path / "xdg" / "embrl_jax" / "jax").iterdir())
    used, _ = _run("-", EMBRL_JAX_COMPILATION_CACHE=str(tmp_path / "mine"))
    assert used == str(tmp_path / "mine")
    used, _ = _run(str(tmp_path / "ignored"), JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax"))
    assert used == str(tmp_path / "jax") and not (tmp_path / "ignored").exists()


def test_a_folder_that_cannot_be_made_leaves_the_cache_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    used, err = _run(str(blocker / "cache"))
    assert used == "None" and "compilation cache off" in err
