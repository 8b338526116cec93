"""The ``embrl`` command's persistent compilation cache (``embrl_jax.cli.command.enable_compilation_cache``).

Which folder the command chooses is tested in this process, with JAX's
setting saved and restored around each test (nothing compiles meanwhile, so
the session's own cache, ``tests/conftest.py``, is not disturbed). That JAX
then writes compiled programs there is tested once in a fresh interpreter,
since JAX opens its cache folder once per process.
"""

import os
import subprocess
import sys
import textwrap

import jax
import pytest

from embrl_jax.cli.command import CACHE_VARIABLE, enable_compilation_cache

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def no_cache(monkeypatch):
    """No cache folder set, as in a fresh interpreter without JAX_COMPILATION_CACHE_DIR; restored afterwards."""
    saved = jax.config.jax_compilation_cache_dir
    monkeypatch.delenv(CACHE_VARIABLE, raising=False)
    jax.config.update("jax_compilation_cache_dir", None)
    yield
    jax.config.update("jax_compilation_cache_dir", saved)


def test_cache_goes_where_asked_and_stays_off_with_none(no_cache, tmp_path):
    assert enable_compilation_cache("none") is None and jax.config.jax_compilation_cache_dir is None
    folder = tmp_path / "cache"
    assert enable_compilation_cache(str(folder)) == str(folder)
    assert folder.is_dir() and jax.config.jax_compilation_cache_dir == str(folder)


def test_default_folder_follows_the_variables(no_cache, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert enable_compilation_cache() == str(tmp_path / "xdg" / "embrl_jax" / "jax")
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "mine"))
    assert enable_compilation_cache() == str(tmp_path / "mine")


def test_jax_own_setting_is_kept(no_cache, tmp_path):
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))  # as JAX_COMPILATION_CACHE_DIR sets it
    assert enable_compilation_cache(str(tmp_path / "ignored")) == str(tmp_path / "jax")
    assert not (tmp_path / "ignored").exists()


def test_a_folder_that_cannot_be_made_leaves_the_cache_off(no_cache, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert enable_compilation_cache(str(blocker / "cache")) is None
    assert jax.config.jax_compilation_cache_dir is None
    assert "compilation cache off" in capsys.readouterr().err


_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax, jax.numpy as jnp
    from embrl_jax.cli.command import enable_compilation_cache
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    enable_compilation_cache(sys.argv[1])
    jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((3, 3))).block_until_ready()
    """
)


@pytest.mark.slow  # a fresh interpreter: the full suite runs it, the fast tier (-m "not slow") does not
def test_a_fresh_process_writes_its_programs_into_the_folder(tmp_path):
    clean = {k: v for k, v in os.environ.items() if k not in (CACHE_VARIABLE, "JAX_COMPILATION_CACHE_DIR")}
    folder = tmp_path / "cache"
    out = subprocess.run([sys.executable, "-c", _SCRIPT, str(folder)], cwd=ROOT, env=clean,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert any(folder.iterdir())
