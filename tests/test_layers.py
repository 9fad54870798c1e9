"""jaxhand's rooms import one way: kinematics -> world -> perception / planning -> sim -> pipeline -> app.

The arrows are read from the import statements themselves (``ast``; imports inside functions count too), so a
new import against the grain fails here; a fresh interpreter then imports each room on its own, which also
shows that a lower room loads nothing of the higher ones (``import jaxhand.planning`` loads no MuJoCo).
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "jaxhand"
RANK = {"kinematics": 0, "world": 1, "perception": 2, "planning": 2, "sim": 3, "pipeline": 4, "app": 5}


def _aliases() -> dict:
    tree = ast.parse((ROOT / "_aliases.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and node.targets[0].id == "MOVED":
            return ast.literal_eval(node.value)
    raise AssertionError("jaxhand/_aliases.py defines no MOVED table")


def _room_of(dotted: str, aliases: dict) -> str | None:
    """The room a ``jaxhand.x.y`` module path lies in; ``"jaxhand"`` for the package facade itself."""
    parts = dotted.split(".")
    if parts[0] != "jaxhand":
        return None
    if len(parts) == 1:
        return "jaxhand"
    if parts[1] in aliases:
        return aliases[parts[1]].split(".")[0]
    return parts[1] if parts[1] in RANK else "jaxhand"


def _imports(path: Path, aliases: dict, root: Path = ROOT):
    """``(line, imported room)`` of every jaxhand import in ``path`` (a file under ``root``, the package)."""
    module = ".".join(path.relative_to(root.parent).with_suffix("").parts)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # "from jaxhand import x": x is a room or an old module path, else a name of the facade
            targets = [f"{base}.{a.name}" for a in node.names] if base == "jaxhand" else [base]
        else:
            continue
        for t in targets:
            room = _room_of(t, aliases)
            if room is not None:
                yield node.lineno, room


def test_rooms_import_only_lower_rooms():
    aliases = _aliases()
    wrong = []
    for room, rank in RANK.items():
        for path in sorted((ROOT / room).rglob("*.py")):
            for line, other in _imports(path, aliases):
                if other == room:
                    continue
                if other == "jaxhand" or RANK[other] >= rank:
                    wrong.append(f"{path.relative_to(ROOT.parent)}:{line} ({room}) imports {other}")
    assert not wrong, "imports against the layer order:\n" + "\n".join(wrong)


def test_checker_sees_an_inverted_import(tmp_path):
    """The check above can fail: a planning module importing the simulator, lazily or relatively, or the
    package facade, is reported."""
    fake = tmp_path / "jaxhand"
    (fake / "planning").mkdir(parents=True)
    (fake / "planning" / "x.py").write_text("def f():\n    from jaxhand import sim\n    from jaxhand import grasp\n")
    (fake / "planning" / "y.py").write_text("from ..sim import validator\nfrom jaxhand import scene, paper_hand\n")
    got = {p.name: sorted(_imports(p, _aliases(), fake)) for p in (fake / "planning").glob("*.py")}
    assert got["x.py"] == [(2, "sim"), (3, "planning")]
    assert got["y.py"] == [(1, "sim"), (2, "jaxhand"), (2, "world")]


@pytest.mark.parametrize("room", list(RANK))
def test_each_room_imports_alone(room):
    """In a fresh interpreter, ``import jaxhand.<room>`` succeeds (no cycle) and loads no higher room."""
    code = (f"import sys, json; import jaxhand.{room}; "
            "print(json.dumps(sorted({m.split('.')[1] for m in sys.modules if m.startswith('jaxhand.')})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr
    loaded = set(json.loads(out.stdout.strip().splitlines()[-1])) - {"_aliases"}
    higher = sorted(r for r in loaded if RANK[r] > RANK[room] or (RANK[r] == RANK[room] and r != room))
    assert not higher, f"import jaxhand.{room} loaded {higher}"
