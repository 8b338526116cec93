"""Sphinx configuration of the embrl_jax documentation.

Build: ``python -m sphinx -W -b html docs docs/_build/html`` (warnings are
errors; ``tests/test_docs.py`` runs the same build). The pages are Markdown
(MyST); the API reference is generated from the docstrings by autodoc
(Google style, read by napoleon). The build needs no network.
"""

import inspect
import os
import pkgutil
import re
import sys

# This checkout's code, ahead of any installed copy of the package.
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)

import embrl_jax  # noqa: E402

project = "embrl_jax"
author = "the embrl_jax authors"
copyright = "the embrl_jax authors"
release = embrl_jax.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build"]
myst_heading_anchors = 3

napoleon_google_docstring = True
napoleon_numpy_docstring = False

# Each object is documented once, in the module that defines it (a module's
# re-exports are excluded on its page); the package pages link to them.
autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "signature"
autodoc_preserve_defaults = True

html_theme = "furo"
html_title = f"embrl_jax {release}"

_FIELD_DOC = re.compile(r"Alias for field number \d+$")


def _resolve(dotted: str):
    """The object at ``dotted`` (a module path followed by attribute names)."""
    return pkgutil.resolve_name(dotted)


def _field_comment(cls, field: str) -> str:
    """The comments at a NamedTuple field: the lines just above it and the one after it on its line."""
    lines = inspect.getsource(cls).splitlines()
    pattern = re.compile(rf"^\s*{re.escape(field)}\s*:[^#]*(?:#\s?(.*))?$")
    for i, line in enumerate(lines):
        match = pattern.match(line)
        if not match:
            continue
        above = []
        j = i - 1
        while j >= 0 and lines[j].strip().startswith("#"):
            above.insert(0, lines[j].strip().lstrip("#").strip())
            j -= 1
        return " ".join([*above, match.group(1) or ""]).strip()
    return ""


def _escape(text: str) -> str:
    """``text`` as plain reStructuredText (comments are not written as markup)."""
    return re.sub(r"([\\*`_|])", r"\\\1", text)


def _document_tuple_fields(app, what, name, obj, options, lines):
    """A NamedTuple field's docstring is "Alias for field number k": show the field's source comment instead.

    The containers' fields carry their shapes in comments
    (``means: jax.Array  # (T+1, D) E[s_t | o_{0:t}]``); this puts them in
    the reference.
    """
    if what != "attribute" or len(lines) != 1 or not _FIELD_DOC.match(lines[0]):
        return
    owner, field = name.rsplit(".", 1)
    comment = _field_comment(_resolve(owner), field)
    lines[:] = [_escape(comment)] if comment else []


def setup(app):
    app.connect("autodoc-process-docstring", _document_tuple_fields)
