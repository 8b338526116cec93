"""The codebase's structural rules, measured on its source (no imports of the code under test).

- No cross-package private imports: outside ``tests/``, no module imports a
  private module or name (leading underscore) of another top-level package
  (``embrl_jax``, ``envs``, ``experiments``, ``benchmarks``). What packages
  share is public.
- Library functions stay short and shallow: no function in ``embrl_jax/``
  has more than ``MAX_LINES`` lines of code (docstring, comments and blank
  lines not counted), and no function is nested more than two closures deep.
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
MAX_DEPTH = 2  # a function inside a function inside a function is the deepest allowed


def _sources(package: str):
    return sorted((ROOT / package).rglob("*.py"))


def _private_imports(path: pathlib.Path) -> list[str]:
    """``module:line imported`` for each private name this file imports from another top-level package."""
    own = path.relative_to(ROOT).parts[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.Import):
            parts, names = None, []
            for alias in node.names:
                if alias.name.split(".")[0] != own and any(p.startswith("_") for p in alias.name.split(".")):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} {alias.name}")
            continue
        else:
            continue
        if parts[0] == own or parts[0] not in PACKAGES:
            continue
        private = [p for p in parts if p.startswith("_")] + [n for n in names if n.startswith("_")]
        if private:
            found.append(f"{path.relative_to(ROOT)}:{node.lineno} from {node.module} import {', '.join(names)}")
    return found


def test_no_cross_package_private_imports():
    found = [hit for package in PACKAGES for path in _sources(package) for hit in _private_imports(path)]
    assert not found, "private names imported across packages:\n" + "\n".join(found)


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
