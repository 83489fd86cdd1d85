"""The benches' one writer: a section replaces only the text between its own markers (created,
under its heading, where the doc has none), and the tables they share."""

from __future__ import annotations

from pathlib import Path

from bench import report


def test_a_section_is_created_then_replaced_in_place(tmp_path: Path) -> None:
    doc = tmp_path / "docs" / "benchmarks.md"
    report.write("sim", "first table", "Simulator (`make bench-sim`)", doc=doc)
    text = doc.read_text()
    assert text.startswith("# Benchmarks") and "## Simulator (`make bench-sim`)\n\n" in text
    assert "<!-- bench-sim:start -->\nfirst table\n<!-- bench-sim:end -->" in text
    other = "<!-- bench-learn:start -->\nlearners' table\n<!-- bench-learn:end -->\n"
    doc.write_text("intro\n" + text + "\nby hand\n" + other)
    report.write("sim", "second table", "Simulator (`make bench-sim`)", doc=doc)
    again = doc.read_text()
    assert "first table" not in again and "second table" in again
    assert again.startswith("intro\n") and again.endswith("\nby hand\n" + other)
    start, end = report.markers("sim")
    assert again.count(start) == again.count(end) == 1
    assert again.count("## Simulator") == 1


def test_a_section_that_carries_its_heading_is_appended_without_another(tmp_path: Path) -> None:
    doc = tmp_path / "benchmarks.md"
    doc.write_text("# Benchmarks\n")
    report.write("api", "## API under load\n\nrows", doc=doc)
    assert doc.read_text() == (
        "# Benchmarks\n\n<!-- bench-api:start -->\n## API under load\n\nrows\n"
        "<!-- bench-api:end -->\n"
    )


def test_a_table_aligns_the_columns_it_is_told() -> None:
    assert report.table(("what", "n"), [("a", 1), ("b", "")], align="lr") == [
        "| what | n |",
        "|---|---:|",
        "| a | 1 |",
        "| b |  |",
    ]


def test_no_write_is_every_benchs_option() -> None:
    args = report.parser("`make bench-x`: what it measures.\n\nMore.").parse_args(["--no-write"])
    assert args.no_write


def test_bench_learn_carries_other_benches_sections_over_when_it_rewrites_results(
    tmp_path: Path,
) -> None:
    from bench.learn import kept_sections

    doc = tmp_path / "results.md"
    assert kept_sections(doc) == ""
    report.write(
        "torchrl", "| a | b |\n|---|---|\n| 1 | 2 |\n", "TorchRL MAPPO on our env", doc=doc
    )
    doc.write_text("# Results\n\nthe learners' tables, rewritten\n" + doc.read_text()[10:])
    kept = kept_sections(doc)
    assert kept.startswith("\n## TorchRL MAPPO on our env\n\n<!-- bench-torchrl:start -->")
    assert kept.rstrip().endswith("<!-- bench-torchrl:end -->") and "| 1 | 2 |" in kept
    # Written after the new text, it is found again: rewriting twice keeps one copy.
    doc.write_text("# Results\n\nnew tables\n" + kept)
    assert kept_sections(doc) == kept
