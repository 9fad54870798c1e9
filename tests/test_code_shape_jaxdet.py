"""Code shape of jaxdet/: no function longer than 100 lines and no class longer than 300 (docstring, comments
and blank lines inside included), so each reads on a screen or two. Walks every module with ``ast``."""
import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "jaxdet"
MAX_FUNCTION_LINES = 100
MAX_CLASS_LINES = 300


def too_long(source: str, path: str = "<source>") -> list[str]:
    """``"path:line kind name (N lines)"`` for every function (methods and nested ones included) longer than
    MAX_FUNCTION_LINES and every class longer than MAX_CLASS_LINES, decorators excluded."""
    out = []
    for node in ast.walk(ast.parse(source, path)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            kind, limit = "function", MAX_FUNCTION_LINES
        elif isinstance(node, ast.ClassDef):
            kind, limit = "class", MAX_CLASS_LINES
        else:
            continue
        n = node.end_lineno - node.lineno + 1
        if n > limit:
            out.append(f"{path}:{node.lineno} {kind} {node.name} ({n} lines > {limit})")
    return out


def test_the_checker_fails_on_long_code():
    long_fn = "def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES
    assert too_long(long_fn) == [f"<source>:1 function f ({MAX_FUNCTION_LINES + 1} lines > {MAX_FUNCTION_LINES})"]
    assert too_long("def f():\n" + "    x = 1\n" * (MAX_FUNCTION_LINES - 1)) == []
    nested = "class C:\n    def m(self):\n        def g():\n" + "            y = 2\n" * MAX_FUNCTION_LINES
    assert [s.split()[1:3] for s in too_long(nested)] == [["function", "m"], ["function", "g"]]
    methods = "".join(f"    def m{i}(self):\n        return {i}\n" for i in range(MAX_CLASS_LINES // 2))
    assert [s.split()[1:3] for s in too_long("class C:\n" + methods)] == [["class", "C"]]


@pytest.mark.parametrize("path", sorted(ROOT.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT.parent)))
def test_jaxdet_functions_and_classes_are_short(path):
    assert too_long(path.read_text(), str(path.relative_to(ROOT.parent))) == []
