"""The documentation: the site builds without warnings, documents the public API, and its examples run.

The site is built as ``python -m sphinx -W -b html docs <folder>`` (warnings
are errors; nothing is fetched from the network). The build tests are
skipped when sphinx, myst-parser or furo is missing: they are the ``docs``
extra, which the ``test`` extra includes. Which blocks of a page are examples
and how they run: ``tests/markdown_examples.py``.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import pathlib
import pkgutil
import re
import subprocess
import sys
import zlib

import pytest

import embrl_jax
import envs
from tests.markdown_examples import DOCS, ROOT, fenced_blocks

PACKAGES = (embrl_jax, envs)
# The page of each package that lists (links or documents) every name of its __all__.
PACKAGE_PAGES = {"embrl_jax": "api/embrl_jax.html", "envs": "api/envs.html"}


def test_fenced_blocks_follow_the_convention():
    text = (
        "```python\nx = 1\n```\n"
        "```text\nnot run\n```\n"
        "````md\n```python\ninside a longer fence\n```\n````\n"
        "1. a step:\n\n   ```python\n   y = x + 1\n   ```\n"
    )
    blocks = fenced_blocks(text, "page.md")
    assert [(b.info, b.line) for b in blocks] == [("python", 2), ("text", 5), ("md", 8), ("python", 15)]
    assert blocks[2].code == "```python\ninside a longer fence\n```"
    assert blocks[3].code == "y = x + 1"


# --------------------------------------------------------------------- the site


def _missing_builder() -> str | None:
    for module in ("sphinx", "myst_parser", "furo"):
        if importlib.util.find_spec(module) is None:
            return module
    return None


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    missing = _missing_builder()
    if missing:
        pytest.skip(f"{missing} is not installed (pip install -e '.[docs]'); the documentation is not built")
    out = tmp_path_factory.mktemp("docs-html")
    done = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html", str(DOCS), str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )
    return done, out


def _inventory(out: pathlib.Path) -> dict[str, str]:
    """``objects.inv`` as ``{full name: role}`` (format 2: four header lines, then zlib-compressed lines)."""
    data = (out / "objects.inv").read_bytes()
    header_end = 0
    for _ in range(4):
        header_end = data.index(b"\n", header_end) + 1
    entries = {}
    for line in zlib.decompress(data[header_end:]).decode("utf-8").splitlines():
        match = re.match(r"(.+?)\s+(\S+):(\S+)\s+-?\d+\s+\S+\s+.*$", line)
        if match and match[2] == "py":
            entries[match[1]] = match[3]
    return entries


def _resolve(dotted: str):
    """The object at ``dotted`` (a module path, then attributes), or None."""
    try:
        return pkgutil.resolve_name(dotted)
    except (ImportError, AttributeError, ValueError):
        return None


def _documented_as(obj, name: str, inventory: dict[str, str]) -> list[str]:
    """The inventory entries that document ``obj`` (a package's ``name``), wherever they are."""
    if inspect.ismodule(obj):
        return [obj.__name__] if inventory.get(obj.__name__) == "module" else []
    return [full for full, role in inventory.items() if role != "module" and full.rsplit(".", 1)[-1] == name
            and _resolve(full) is obj]


@pytest.mark.slow
def test_site_builds_without_warnings(site):
    done, out = site
    assert done.returncode == 0, f"sphinx-build -W failed:\n{done.stderr[-4000:]}"
    assert (out / "index.html").exists()


@pytest.fixture(scope="module")
def built(site):
    """``(output folder, objects.inv entries)`` of a build that succeeded."""
    done, out = site
    assert done.returncode == 0, "the build failed (see test_site_builds_without_warnings)"
    return out, _inventory(out)


@pytest.mark.slow
@pytest.mark.parametrize("package", PACKAGES, ids=lambda p: p.__name__)
def test_api_reference_documents_every_exported_name(built, package):
    out, inventory = built
    page = (out / PACKAGE_PAGES[package.__name__]).read_text(encoding="utf-8")
    undocumented, unlisted = [], []
    for name in package.__all__:
        places = _documented_as(getattr(package, name), name, inventory)
        if not places:
            undocumented.append(name)
        elif not any(f'#{anchor}"' in page or f'id="{anchor}"' in page for full in places
                     for anchor in (full, f"module-{full}")):
            unlisted.append(name)
    assert not undocumented, f"{package.__name__}.__all__ names with no entry in the API reference: {undocumented}"
    assert not unlisted, f"{package.__name__}.__all__ names not linked from {PACKAGE_PAGES[package.__name__]}: {unlisted}"


@pytest.mark.slow
@pytest.mark.parametrize("package", PACKAGES, ids=lambda p: p.__name__)
def test_api_reference_covers_every_public_module(built, package):
    _, inventory = built
    modules = [package.__name__] + [
        info.name for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
        if not any(part.startswith("_") for part in info.name.split("."))
    ]
    missing = [name for name in modules if inventory.get(name) != "module"]
    assert not missing, f"public modules without a page section in docs/api/: {missing}"
