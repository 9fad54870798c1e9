"""experiments/README.md is the map of the current results: every file under experiments/results/ outside
archive/ is named there, and every experiments/ path it names exists."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
# a path as the docs write it, from "experiments/" up to a space, backtick, comma or bracket; {a,b} alternatives
_PATH = re.compile(r"experiments/(?:[A-Za-z0-9_./-]|\{[A-Za-z0-9_.,-]*\})*[A-Za-z0-9_/}-]")
_BRACES = re.compile(r"\{([^{}]*)\}")


def _expand(path: str) -> list[str]:
    """Shell-style brace alternatives: ``a_{x,y}.json`` -> ``a_x.json``, ``a_y.json``."""
    m = _BRACES.search(path)
    if m is None:
        return [path]
    return [q for alt in m.group(1).split(",") for q in _expand(path[:m.start()] + alt + path[m.end():])]


def named_paths(text: str) -> set[str]:
    """The experiments/ paths a markdown text names (a trailing "/" kept: it names a folder), leaving out
    patterns with an upper-case placeholder segment (``experiments/AREA/script.py``)."""
    paths = {q for m in _PATH.finditer(text) for q in _expand(m.group(0))}
    return {p for p in paths if not any(seg.isupper() for seg in re.split(r"[/.]", p))}


def unnamed_results(named: set[str], results: Path = RESULTS, root: Path = ROOT) -> list[str]:
    """Files under ``results`` outside archive/ that no named path covers (the file itself or a folder above it)."""
    covered = {n.rstrip("/") for n in named}
    out = []
    for f in sorted(p for p in results.rglob("*") if p.is_file()):
        rel = f.relative_to(root).as_posix()
        if rel.startswith("experiments/results/archive/"):
            continue
        parts = rel.split("/")
        if not any("/".join(parts[:i]) in covered for i in range(3, len(parts) + 1)):
            out.append(rel)
    return out


def missing_paths(named: set[str], root: Path = ROOT) -> list[str]:
    return sorted(n for n in named if not (root / n).exists())


@pytest.fixture(scope="module")
def named():
    return named_paths((ROOT / "experiments" / "README.md").read_text())


def test_every_current_result_is_named(named):
    assert unnamed_results(named) == [], "not in experiments/README.md: name them there or git mv them to archive/"


def test_every_named_path_exists(named):
    assert missing_paths(named) == []


def test_results_lie_in_an_area_or_the_archive():
    stray = [p.name for p in RESULTS.iterdir() if p.is_file()]
    assert stray == [], "experiments/results/ holds only area folders and archive/"


def test_docs_and_code_name_existing_experiment_paths():
    """README.md, BENCHMARKS.md, the Makefile and every module, test and doc under jaxdet/, jaxhand/ and tests/
    name only experiments/ paths that exist (the history documents keep the paths as they were written)."""
    files = [ROOT / "README.md", ROOT / "BENCHMARKS.md", ROOT / "Makefile"]
    for top in ("jaxdet", "jaxhand", "tests"):
        files += [p for p in (ROOT / top).rglob("*") if p.suffix in (".py", ".md") and p.name != Path(__file__).name]
    stale = {f.relative_to(ROOT).as_posix(): missing_paths(named_paths(f.read_text())) for f in files}
    assert {f: m for f, m in stale.items() if m} == {}


def test_the_checks_can_fail(tmp_path):
    """An unnamed current file and a named path that does not exist are both reported."""
    res = tmp_path / "experiments" / "results"
    (res / "ops").mkdir(parents=True)
    (res / "archive").mkdir()
    (res / "ops" / "named.jsonl").write_text("{}")
    (res / "ops" / "stray.jsonl").write_text("{}")
    (res / "archive" / "old.jsonl").write_text("{}")
    (res / "detector" / "run").mkdir(parents=True)
    (res / "detector" / "run" / "log.jsonl").write_text("{}")
    named = named_paths("`experiments/results/ops/named.jsonl`, experiments/results/detector/run/ and "
                        "`experiments/results/ops/gone.jsonl`; `experiments/results/AREA/` is a pattern.")
    assert named_paths("`experiments/results/x_{,b_}{1,2}.json`") == {
        f"experiments/results/x_{a}{n}.json" for a in ("", "b_") for n in (1, 2)}
    assert unnamed_results(named, res, tmp_path) == ["experiments/results/ops/stray.jsonl"]
    assert missing_paths(named, tmp_path) == ["experiments/results/ops/gone.jsonl"]
