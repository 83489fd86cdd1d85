"""bench/'s modules import one way: none imports a module that imports it back, however
indirectly (an import inside a function counts as much as one at the top), and none imports the
test suite. The clock and the host are read in bench/runner.py alone, so every bench times its
cases and describes its machine the same way, and Markdown tables are written by bench/report.py
alone (`report.table`), so every bench's tables are built the same way."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"
# What only bench/runner.py calls: the clocks, the load average and the core count.
MEASURES = {"perf_counter", "process_time", "getloadavg", "cpu_count"}
# A piece of a Markdown table's rule line (`|---|---:|`), which only bench/report.py writes.
RULE = re.compile(r"\|\s*:?-{3,}|-{3,}:?\s*\|")


def modules(folder: Path) -> dict[str, Path]:
    return {f"{folder.name}.{p.stem}": p for p in sorted(folder.glob("*.py"))}


def imported(path: Path, package: str, known: set[str]) -> set[str]:
    """The modules of `package` that the file imports, anywhere in it."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package itself
                base = f"{package}.{base}".rstrip(".")
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        found |= {n for n in names if n in known}
    return found


def cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """A path that comes back to where it started, or None."""
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(unit: str, path: list[str]) -> list[str] | None:
        state[unit] = 1
        for nxt in sorted(edges.get(unit, ())):
            if state.get(nxt) == 1:
                return [*path, unit, nxt]
            if nxt not in state and (found := visit(nxt, [*path, unit])):
                return found
        state[unit] = 2
        return None

    for unit in sorted(edges):
        if unit not in state and (found := visit(unit, [])):
            return found
    return None


def edges_of(folder: Path) -> dict[str, set[str]]:
    mods = modules(folder)
    return {name: imported(path, folder.name, set(mods)) - {name} for name, path in mods.items()}


def test_bench_imports_without_a_cycle() -> None:
    assert cycle(edges_of(BENCH)) is None


def test_the_cycle_check_sees_a_lazy_cycle(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("from pkg.b import f\n")
    (pkg / "b.py").write_text("def f():\n    from pkg import c\n")
    (pkg / "c.py").write_text("from . import a\n")
    assert cycle(edges_of(pkg)) == ["pkg.a", "pkg.b", "pkg.c", "pkg.a"]
    (pkg / "c.py").write_text("")
    assert cycle(edges_of(pkg)) is None


def test_bench_imports_nothing_of_the_test_suite() -> None:
    tops = {
        (a.name if isinstance(node, ast.Import) else node.module or "").split(".")[0]
        for path in modules(BENCH).values()
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, (ast.Import, ast.ImportFrom)) and not getattr(node, "level", 0)
        for a in node.names
    }
    assert "tests" not in tops


def test_only_the_runner_reads_the_clock_and_the_host() -> None:
    found = [
        f"{path.relative_to(ROOT)}:{node.lineno}"
        for name, path in modules(BENCH).items()
        if name != "bench.runner"
        for node in ast.walk(ast.parse(path.read_text()))
        if (isinstance(node, ast.Attribute) and node.attr in MEASURES)
        or (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and "/proc/" in node.value
        )
    ]
    assert found == []


def rule_lines(path: Path) -> list[str]:
    """Where the file writes a piece of a Markdown rule line itself: a string constant, or the
    literal part of an f-string, that holds one."""
    return [
        f"{path.relative_to(path.parent.parent)}:{node.lineno}"
        for node in ast.walk(ast.parse(path.read_text(), str(path)))
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and RULE.search(node.value)
    ]


def test_only_the_report_writer_writes_a_table_rule() -> None:
    found = [
        where
        for name, path in modules(BENCH).items()
        if name != "bench.report"
        for where in rule_lines(path)
    ]
    assert found == [], "build the table with bench.report.table"


# Ways a bench could write a rule line by hand, one a line: each must be seen.
HAND_MADE = """\
print("|---|---|")
lines = ["| a | b |", "|---|---:|"]
lines = [f"| {a} | b |\\n|---|---|"]
rule = f"|{'---:|' * n}"
rule = "|" + "---|" * n
"""


def test_the_rule_check_sees_a_hand_made_table(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    for i, line in enumerate(HAND_MADE.splitlines()):
        (pkg / f"m{i}.py").write_text(line + "\n")
        assert rule_lines(pkg / f"m{i}.py") == [f"pkg/m{i}.py:1"], line
    (pkg / "m.py").write_text('text = "| a | b |" + " - a list, -- and a dash ---"\n')
    assert rule_lines(pkg / "m.py") == []
