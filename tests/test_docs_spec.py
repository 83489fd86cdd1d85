"""The project carries its own specification (docs/scenarios.md); these checks keep the parts
that the code states as numbers true to the code, and every citation of a section pointing at
one that exists."""

from __future__ import annotations

import re
from pathlib import Path

from sim.spec import LIMITS, MAX_AGENT_COVER

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = (ROOT / "docs" / "scenarios.md").read_text()


def sections(text: str) -> set[str]:
    """Each heading, and its name without the parenthesis that follows it."""
    names = {m.group(1).strip() for m in re.finditer(r"^##+ (.+)$", text, re.M)}
    return names | {name.split(" (")[0] for name in names}


def test_the_limits_table_is_sim_spec_limits() -> None:
    table = dict(
        (m.group(1), (float(m.group(2)), float(m.group(3))))
        for m in re.finditer(r"^\| `(\w+)` \| ([-\d.e+]+) \| ([-\d.e+]+) \|$", SCENARIOS, re.M)
    )
    assert table == {k: (float(lo), float(hi)) for k, (lo, hi) in LIMITS.items()}
    assert f"at most {MAX_AGENT_COVER:g} of the map" in SCENARIOS


def test_every_cited_section_exists() -> None:
    """A comment that cites `docs/scenarios.md, "<section>"` names a heading of it."""
    cited = {
        (path.relative_to(ROOT), m.group(1))
        for folder in ("sim", "learn", "app", "worker")
        for path in (ROOT / folder).rglob("*.py")
        for m in re.finditer(r'docs/scenarios\.md, "([^"]+)"', path.read_text())
    }
    assert cited, "no section of docs/scenarios.md is cited"
    assert {c for c in cited if c[1] not in sections(SCENARIOS)} == set()
