"""The one writer of the benches' generated text: each bench owns one section of
docs/benchmarks.md (or docs/results.md), between its markers `<!-- bench-NAME:start -->` and
`<!-- bench-NAME:end -->`; what lies around the markers is written by hand and left alone.

`table` is the Markdown table every section builds, and `parser` the command line every bench
starts from, with `--no-write` to print a section without touching docs/.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
BENCHMARKS = DOCS / "benchmarks.md"
NEW_DOC = "# Benchmarks\n\nEach benchmark writes its own section.\n"


def markers(name: str) -> tuple[str, str]:
    return f"<!-- bench-{name}:start -->", f"<!-- bench-{name}:end -->"


def write(name: str, text: str, heading: str | None = None, doc: Path = BENCHMARKS) -> None:
    """Replace the text between bench-`name`'s markers in `doc`; where it has none, append the
    section (under `## heading` when given; some sections carry their heading inside)."""
    start, end = markers(name)
    section = f"{start}\n{text}\n{end}"
    body = doc.read_text() if doc.exists() else NEW_DOC
    if start in body and end in body:
        head, rest = body.split(start, 1)
        body = head + section + rest.split(end, 1)[1]
    else:
        body = body.rstrip("\n") + (f"\n\n## {heading}" if heading else "") + f"\n\n{section}\n"
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text(body)


def publish(name: str, text: str, heading: str | None = None, *, write_docs: bool = True) -> None:
    """Print a bench's section and, unless told not to, write it into docs/benchmarks.md."""
    print(text)
    if write_docs:
        write(name, text, heading)
        print(f"\nwrote the bench-{name} section of {BENCHMARKS.relative_to(ROOT)}")


def table(head: Sequence[str], rows: Iterable[Sequence[object]], align: str = "") -> list[str]:
    """A Markdown table's lines; `align` has a letter per column, `r` for right-aligned ones."""
    rule = ["---:" if align[i : i + 1] == "r" else "---" for i in range(len(head))]
    return [
        "| " + " | ".join(head) + " |",
        "|" + "|".join(rule) + "|",
        *("| " + " | ".join(str(c) for c in row) + " |" for row in rows),
    ]


def parser(doc: str | None, *, no_write: bool = True) -> argparse.ArgumentParser:
    """A bench's command line, described by its docstring's first line, with `--no-write`."""
    ap = argparse.ArgumentParser(description=(doc or "").strip().splitlines()[0])
    if no_write:
        ap.add_argument(
            "--no-write", action="store_true", help="print the section, leave docs/ as it is"
        )
    return ap
