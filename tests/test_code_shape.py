"""Shape of the code a newcomer reads: no function in jaxdet/ or jaxhand/ longer than 100 lines (docstring included) and
no class longer than 300, counted from the ``def`` / ``class`` line to the last line of its body (``ast``)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jaxdet", "jaxhand")
MAX_FUNCTION, MAX_CLASS = 100, 300

def oversize(source: str, where: str) -> dict:
    """``{"where:qualified.name": lines}`` of the functions over MAX_FUNCTION and classes over MAX_CLASS."""
    out = {}

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                first = min([child.lineno] + [d.lineno for d in child.decorator_list])
                lines = child.end_lineno - first + 1
                limit = MAX_CLASS if isinstance(child, ast.ClassDef) else MAX_FUNCTION
                if lines > limit:
                    out[f"{where}:{name}"] = lines
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return out


def test_no_long_functions_or_classes():
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found.update(oversize(path.read_text(), str(path.relative_to(ROOT))))
    assert not found, "functions over 100 lines / classes over 300: " + ", ".join(f"{k} ({v})" for k, v in found.items())


def test_checker_counts_lines():
    """The counter sees a 101-line function (nested ones too, decorators included) and a 301-line class."""
    body = "\n".join(f"    x{i} = {i}" for i in range(100))
    src = f"def long():\n{body}\n\ndef short():\n    pass\n\nclass C:\n    @staticmethod\n    def m():\n{body.replace('    ', '        ')}\n"
    assert oversize(src, "m.py") == {"m.py:long": 101, "m.py:C.m": 102}
    cls = "class Big:\n" + "\n".join(f"    y{i} = {i}" for i in range(300)) + "\n"
    assert oversize(cls, "c.py") == {"c.py:Big": 301}
