"""make bench-sim writes only its own marker section of docs/benchmarks.md."""

from __future__ import annotations

from pathlib import Path

import pytest

import bench.sim as bench_sim


def test_section_is_created_then_replaced_in_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    doc = tmp_path / "docs" / "benchmarks.md"
    monkeypatch.setattr(bench_sim, "DOC", doc)
    bench_sim.write_section("first table")
    text = doc.read_text()
    assert text.startswith("# Benchmarks") and "first table" in text
    other = "<!-- bench-learn:start -->\nlearners' table\n<!-- bench-learn:end -->\n"
    doc.write_text("intro\n" + text + "\n" + other)
    bench_sim.write_section("second table")
    again = doc.read_text()
    assert "first table" not in again and "second table" in again
    assert again.startswith("intro\n") and again.endswith(other)
    assert again.count(bench_sim.START) == 1 and again.count(bench_sim.END) == 1
