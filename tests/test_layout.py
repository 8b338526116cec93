"""The codebase's structural rules, measured on its source (no imports of the code under test).

- No private names across modules: outside ``tests/``, no module imports a
  private module or name (leading underscore) of another module of
  ``embrl_jax``, ``envs``, ``experiments`` or ``benchmarks``, or reads one
  as an attribute of a module it imported (``em._project``). What two
  modules share is public in one of them.
- Library functions stay short and shallow: no function in ``embrl_jax/``
  has more than ``MAX_LINES`` lines of code (docstring, comments and blank
  lines not counted), and no function is nested more than two closures deep.
- Modules stay short: a module of ``embrl_jax/`` over ``MAX_MODULE_LINES``
  lines says why at its top (a ``Length:`` paragraph in its docstring).
- No test module imports another (``test_*.py``, also inside code a test
  runs as a string): what several share lives in a helper module of
  ``tests/``, so that a test file can be moved, renamed or run alone.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("embrl_jax", "envs", "experiments", "benchmarks")
MAX_LINES = 70
MAX_MODULE_LINES = 500
MAX_DEPTH = 2  # a function inside a function inside a function is the deepest allowed
_NAMEDTUPLE_API = ("_fields", "_replace", "_asdict", "_make", "_field_defaults")  # public, despite the underscore


def _sources(package: str):
    return sorted((ROOT / package).rglob("*.py"))


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _private_imports(path: pathlib.Path) -> list[str]:
    """``file:line what`` for each private name of another of our modules that this file imports or reads."""
    own, found, modules = _module_name(path), [], set()
    where = lambda node, text: f"{path.relative_to(ROOT)}:{node.lineno} {text}"
    private = lambda name: name.startswith("_") and not name.startswith("__") and name not in _NAMEDTUPLE_API

    def hidden(dotted: str) -> bool:
        """A private part of ``dotted`` that ``own`` may not see: a private module is its package's."""
        parts = dotted.split(".")
        return any(private(part) and not (own + ".").startswith(".".join(parts[:i]) + ".")
                   for i, part in enumerate(parts) if i > 0)

    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] not in PACKAGES:
                continue
            for alias in node.names:
                if node.module != own and (hidden(node.module) or private(alias.name)):
                    found.append(where(node, f"from {node.module} import {alias.name}"))
                modules.add(alias.asname or alias.name)  # may be a module (from embrl_jax import em)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] not in PACKAGES:
                    continue
                if hidden(alias.name):
                    found.append(where(node, f"import {alias.name}"))
                modules.add(alias.asname or alias.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and private(node.attr) and isinstance(node.value, ast.Name):
            if node.value.id in modules:
                found.append(where(node, f"{node.value.id}.{node.attr}"))
    return found


def test_no_private_names_across_modules():
    found = [hit for package in PACKAGES for path in _sources(package) for hit in _private_imports(path)]
    assert not found, "private names used across modules:\n" + "\n".join(found)


def _is_test_module(module: str) -> bool:
    parts = module.split(".")
    return parts[0] == "tests" and any(part.startswith("test_") for part in parts[1:])


def _test_module_imports(source: str) -> list[tuple[int, str]]:
    """``(line, module)`` for each ``tests.…test_*`` module that ``source`` imports, also in its strings of code."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found += [(node.lineno, node.module)] if _is_test_module(node.module) else []
        elif isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names if _is_test_module(alias.name)]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and "import" in node.value:
            try:  # a script that a test runs in a subprocess
                found += [(node.lineno, module) for _, module in _test_module_imports(node.value)]
            except SyntaxError:
                pass
    return found


@pytest.mark.parametrize("path", _sources("embrl_jax"), ids=lambda p: str(p.relative_to(ROOT)))
def test_long_modules_say_why(path):
    source = path.read_text()
    if len(source.splitlines()) > MAX_MODULE_LINES:
        doc = ast.get_docstring(ast.parse(source)) or ""
        assert "\nLength: " in "\n" + doc, f"{path.relative_to(ROOT)} has over {MAX_MODULE_LINES} lines and no Length: paragraph"


def test_no_test_module_imports_another():
    found = [f"{path.relative_to(ROOT)}:{line} {module}" for path in sorted((ROOT / "tests").rglob("*.py"))
             for line, module in _test_module_imports(path.read_text())]
    assert not found, "test modules imported by other modules (move what they share to a helper):\n" + "\n".join(found)


def _code_lines(node: ast.AST, source_lines: list[str]) -> int:
    """Lines of ``node`` that hold code: not blank, not comments, not its docstring."""
    body = node.body
    skip = set()
    if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
        if isinstance(body[0].value.value, str):
            skip = set(range(body[0].lineno, body[0].end_lineno + 1))
    count = 0
    for number in range(node.lineno, node.end_lineno + 1):
        text = source_lines[number - 1].strip()
        if number not in skip and text and not text.startswith("#"):
            count += 1
    return count


def _functions(tree: ast.AST, depth: int = 0):
    """``(node, depth)`` for every function, ``depth`` 0 at module or class level."""
    for child in ast.iter_child_nodes(tree):
        if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield child, depth
            yield from _functions(child, depth + 1)
        else:
            yield from _functions(child, depth)


@pytest.mark.parametrize("path", _sources("embrl_jax"), ids=lambda p: str(p.relative_to(ROOT)))
def test_library_functions_are_short_and_shallow(path):
    source = path.read_text()
    lines = source.splitlines()
    too_long, too_deep = [], []
    for node, depth in _functions(ast.parse(source)):
        if depth == 0 and _code_lines(node, lines) > MAX_LINES:
            too_long.append(f"{node.name} ({_code_lines(node, lines)} lines)")
        if depth > MAX_DEPTH:
            too_deep.append(f"{node.name} (line {node.lineno}, depth {depth})")
    assert not too_long, f"functions over {MAX_LINES} lines of code: {too_long}"
    assert not too_deep, f"functions nested more than {MAX_DEPTH} closures deep: {too_deep}"
