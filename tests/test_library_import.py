"""`cogrl library import` checks each case as the API checks a job's body: an export from another
deployment is data, not trust. One bad case refuses the whole file, naming its line, case and
field, and leaves the database as it was; on real PostgreSQL, through the CLI."""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from app.db import engine_for
from app.library import curation, exchange
from app.library.control import parse_choice
from app.migrate import migrate_database
from app.models import Case, CaseEvent, CaseResult, Spec
from tests.conftest import create_database, drop_database
from tests.test_cognition import CONTAINMENT, FORMATION, file
from worker.cli import cli

Edit = Callable[[dict[str, Any]], None]


def put(path: str, value: Any) -> Edit:
    """An edit of a case record at a dotted path (list indices as numbers)."""

    def edit(rec: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = rec
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node[p]
        node[int(last) if isinstance(node, list) else last] = value

    return edit


# (edit of the second case, words the refusal must hold: the field and what is wrong)
BAD: list[tuple[Edit, str]] = [
    (put("case.hyperparameters.lr", -1.0), "case.hyperparameters.lr: Input should be greater"),
    (put("case.hyperparameters.warp", 3), "case.hyperparameters.warp: Extra inputs"),
    (put("case.hyperparameters.batch_size", True), "case.hyperparameters.batch_size"),
    (put("case.algorithm", "gpt"), "case.algorithm: unknown algorithm 'gpt'"),
    (put("case.status", "deleted"), "case.status: Input should be 'active' or 'quarantined'"),
    (put("case.score", float("nan")), "case.score: Input should be a finite number"),
    (put("case.score", 7.0), "case.score: Input should be less than or equal to 1.00101"),
    (put("case.score_std", -0.1), "case.score_std: Input should be greater than or equal to 0"),
    (put("case.restarts", 0), "case.restarts: Input should be greater than or equal to 1"),
    (put("case.restarts", True), "case.restarts: Input should be a valid integer"),
    (put("case.metrics.success_rate.mean", float("inf")), "case.metrics.success_rate.mean"),
    (put("case.created_at", "yesterday"), "case.created_at"),
    (put("results.0.score", float("nan")), "results.0.score: Input should be a finite number"),
    (put("results.0.hyperparameters.gamma", 2.0), "results.0.hyperparameters.gamma"),
    (put("results.0.outcome", "won"), "results.0.outcome"),
    (put("results.0.budget_env_steps", 2**40), "results.0.budget_env_steps"),
    (put("events.0.action", "delete"), "events.0.action"),
    (put("spec.body.n_agents", 10_000), "spec.body.n_agents"),
]


@pytest.fixture(scope="module")
def empty_url() -> Iterator[str]:
    """A second deployment's database, migrated and empty."""
    name = f"cogrl_import_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    try:
        migrate_database(url)
        yield url
    finally:
        engine_for(url).dispose()
        drop_database(name)


def rows(url: str) -> dict[str, int]:
    with Session(engine_for(url)) as s:
        return {
            t.__tablename__: s.scalar(select(func.count()).select_from(t)) or 0
            for t in (Case, CaseResult, CaseEvent, Spec)
        }


def test_an_import_with_one_bad_case_is_refused_whole(
    lib: Any, tmp_path: Path, empty_url: str
) -> None:
    file(lib, FORMATION, mean=0.7)
    quarantined = file(lib, CONTAINMENT, mean=0.4)
    curation.set_status(
        lib, lib.get(Case, quarantined.case_id), status="quarantined", actor="a", reason="b"
    )
    header, *cases = list(exchange.export_lines(lib))
    assert [json.loads(c)["spec"]["kind"] for c in cases] == ["formation", "containment"]
    runner = CliRunner()
    for edit, words in BAD:
        second = json.loads(cases[1])
        edit(second)
        # json.dumps writes NaN and Infinity as a Python export could; JSON has neither.
        path = tmp_path / "bad.jsonl"
        path.write_text("\n".join([header, cases[0], json.dumps(second)]) + "\n")
        out = runner.invoke(cli, ["library", "import", str(path), "--database-url", empty_url])
        assert out.exit_code == 1, (words, out.output)
        said = " ".join(out.output.split())  # rich wraps long lines
        assert "line 3 (case 2):" in said and words in said, (words, said)
        assert "nothing was imported" in said
        assert rows(empty_url) == {t: 0 for t in rows(empty_url)}, words

    # The same file unedited is imported whole: the refusals above came from the edits alone.
    good = tmp_path / "good.jsonl"
    good.write_text("\n".join([header, *cases]) + "\n")
    out = runner.invoke(cli, ["library", "import", str(good), "--database-url", empty_url])
    assert out.exit_code == 0 and "imported 2 case(s)" in out.output, out.output
    with Session(engine_for(empty_url)) as s:
        assert sorted(s.scalars(select(Case.status))) == ["active", "quarantined"]


def test_an_imported_case_stores_its_full_validated_hyperparameters(lib: Any) -> None:
    """Defaults the exporting deployment left out are filled in, as a job's are at submit."""
    file(lib, FORMATION, mean=0.7, hp={"lr": 2e-3})
    header, line = list(exchange.export_lines(lib))
    rec = json.loads(line)
    rec["case"]["hyperparameters"] = {"lr": 2e-3}
    rec["results"][0]["hyperparameters"] = {"lr": 2e-3}
    for table in (CaseEvent, CaseResult, Case):
        lib.query(table).delete()
    counts = exchange.import_lines(lib, [header, json.dumps(rec)], actor="t", source="t")
    assert counts == {"imported": 1, "existing": 0, "results": 1, "policies": 0}
    case = lib.scalar(select(Case))
    full = parse_choice("crl_cbam", {"lr": 2e-3})
    assert case.hyperparameters == full and len(full) > 1
    assert lib.scalar(select(CaseResult.hyperparameters)) == full
