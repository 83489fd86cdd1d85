"""The policy registry on real PostgreSQL: names and versions that count up per name (race-safe,
and given to the rows a migration finds), the listing that shows each key what
find_policy_for shows it, its filters and pages, PATCH and its refusals, the champion alias that
follows a case's incumbent, weights carried by `cogrl library export --with-weights` into a fresh
database with their checksums, the client and `cogrl policies`."""

from __future__ import annotations

import json
import threading
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from rich.console import Console
from sqlalchemy import delete, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from app.artifacts.moving import to_rows
from app.artifacts.service import artifact_bytes
from app.auth import keys
from app.auth.service import Principal
from app.db import engine_for, utcnow
from app.library import curation, exchange
from app.library import warm_start as warm_starts
from app.migrate import migrate_database
from app.models import (
    Artifact,
    Case,
    Job,
    PolicyName,
    PolicyRecord,
    next_policy_version,
)
from app.policies import queries as registry
from app.policies import service as policy_access
from cogrl.client import Client, NotFound, ValidationError
from tests.conftest import create_database, drop_database
from tests.test_transfer import FIVE, SEVEN, solved
from worker.cli import cli


def key(db: Any, scope: str, name: str) -> tuple[str, dict[str, str]]:
    issued = keys.create_key(db, scope=scope, name=name)
    return issued.id, {"Authorization": f"Bearer {issued.key}"}


def ids(page: dict[str, Any]) -> list[str]:
    return [p["id"] for p in page["items"]]


# --- names and versions ------------------------------------------------------------------------


def test_versions_count_up_per_name_and_a_new_name_takes_its_next(lib: Any, blob: bytes) -> None:
    """Named from the scenario (the presets' short form), numbered in creation order per name; a
    rename takes the next version under the new name, and a version once given is not given
    again (the counter is the name's, not a max over the rows)."""
    fives = [solved(lib, FIVE, blob)[1] for _ in range(3)]
    (_, seven), (_, wide) = solved(lib, SEVEN, blob), solved(lib, FIVE.replace(map_size=6.0), blob)
    base = {p.name for p in fives}
    assert base == {"formation-5"} and (seven.name, wide.name) == ("formation-7", "formation-5-6m")
    first = fives[0].version
    assert [p.version for p in fives] == [first, first + 1, first + 2]
    mine = f"mine-{uuid.uuid4().hex[:8]}"
    policy_access.rename(fives[1], mine)
    lib.flush()
    assert (fives[1].name, fives[1].version) == (mine, 1)
    policy_access.rename(fives[2], mine)
    policy_access.rename(fives[0], "formation-5")  # the same name: no new version
    lib.flush()
    assert (fives[2].version, fives[0].version) == (2, first)
    assert solved(lib, FIVE, blob)[1].version == first + 3  # not first + 1, freed by the rename
    # Two rows of one name and version are refused by the schema itself.
    clash = update(PolicyRecord).where(PolicyRecord.id == fives[0].id).values(name=mine, version=1)
    with pytest.raises(IntegrityError), lib.begin_nested():
        lib.execute(clash)


def test_two_transactions_taking_a_version_at_once_get_two(database: str) -> None:
    """The counter row's lock: the second waits for the first to commit, then counts on from it."""
    name = f"race-{uuid.uuid4().hex[:8]}"
    engine = engine_for(database)
    got: dict[str, int] = {}
    try:
        with engine.connect() as a, engine.connect() as b:
            with a.begin():
                got["a"] = next_policy_version(a, name)

                def second() -> None:
                    with b.begin():
                        got["b"] = next_policy_version(b, name)

                t = threading.Thread(target=second)
                t.start()
                t.join(0.5)
                assert t.is_alive() and "b" not in got  # waiting on a's row lock
            t.join(10)
        assert got == {"a": 1, "b": 2}
    finally:
        with engine.begin() as c:
            c.execute(delete(PolicyName).where(PolicyName.name == name))


# --- the listing: visibility, filters, pages ---------------------------------------------------


def test_each_key_lists_its_own_and_published_policies_and_an_admin_all(
    keyed: TestClient, lib: Any, blob: bytes
) -> None:
    alice, a_auth = key(lib, "submit", "alice")
    bob, b_auth = key(lib, "submit", "bob")
    _, admin = key(lib, "admin", "admin")
    _, pa = solved(lib, FIVE, blob, owner=alice)
    _, pb = solved(lib, SEVEN, blob, owner=bob)
    _, shared = solved(lib, FIVE.replace(n_agents=6), blob, owner="carol")
    policy_access.publish(shared, "admin")
    _, service = solved(lib, FIVE.replace(n_agents=8), blob)  # no owner, unpublished
    mine = {pa.id, pb.id, shared.id, service.id}

    def listed(auth: dict[str, str]) -> set[str]:
        resp = keyed.get("/v1/policies", params={"limit": 200}, headers=auth)
        assert resp.status_code == 200, resp.text
        return set(ids(resp.json())) & mine

    assert listed(a_auth) == {pa.id, shared.id}
    assert listed(b_auth) == {pb.id, shared.id}
    assert listed(admin) == mine
    assert keyed.get(f"/v1/policies/{pb.id}", headers=a_auth).status_code == 404
    # The listing's SQL and find_policy_for are one rule: the same answer for every pair.
    for who in (Principal(alice, "submit"), Principal(bob, "submit"), Principal("x", "admin")):
        page = registry.list_policies(lib, who, registry.PolicyFilter(), 200)
        seen = {p.id for p in page.items} & mine
        assert seen == {p for p in mine if policy_access.find_policy_for(lib, who, p)}


def test_filters_and_pages(client: TestClient, lib: Any, blob: bytes) -> None:
    tag = f"t-{uuid.uuid4().hex[:8]}"
    made = [solved(lib, FIVE if i % 2 else SEVEN, blob) for i in range(5)]
    for i, (_, p) in enumerate(made):
        p.created_at = utcnow() - timedelta(minutes=10 - i)  # distinct, in creation order
        policy_access.set_tags(p, [tag, "even" if i % 2 == 0 else "odd"])
    lib.flush()
    newest_first = [p.id for _, p in reversed(made)]

    def page(**params: Any) -> dict[str, Any]:
        resp = client.get("/v1/policies", params={"tag": tag, **params})
        assert resp.status_code == 200, resp.text
        return resp.json()

    assert ids(page()) == newest_first and page()["total"] == 5
    walked, cursor = [], None
    while True:
        got = page(limit=2, **({"cursor": cursor} if cursor else {}))
        walked += ids(got)
        cursor = got["next"]
        if cursor is None:
            break
    assert walked == newest_first
    assert ids(page(limit=2, offset=2)) == newest_first[2:4]
    item = page(limit=1)["items"][0]
    expected = {"id", "name", "version", "tags", "algorithm", "job_id", "run_id", "case_id"}
    assert expected | {"metrics", "published", "created_at", "aliases"} <= set(item)
    assert item["tags"] == sorted([tag, "even"])
    case, p = made[4]
    assert ids(page(job=p.job_id)) == [p.id]
    assert ids(page(case=case.id)) == [q.id for c, q in reversed(made) if c.id == case.id]
    assert ids(page(name="formation-7")) == [
        q.id for c, q in reversed(made) if q.name.endswith("7")
    ]
    assert len(ids(page(tag="odd"))) >= 2 and set(ids(page(tag="odd"))) >= {made[1][1].id}
    assert ids(page(algorithm="maddpg")) == []
    assert page(alias="champion")["items"] != []  # each case's last policy: the higher mean wins
    for bad in ({"alias": "best"}, {"case": "not-an-id"}, {"limit": 500}, {"name": "a\x00"}):
        resp = client.get("/v1/policies", params=bad)
        assert resp.status_code == 422, (bad, resp.text)
        assert resp.headers["content-type"] == "application/problem+json"
        assert resp.json()["errors"][0]["loc"] == ["query", next(iter(bad))]


# --- PATCH -------------------------------------------------------------------------------------


def test_patch_renames_and_tags_and_refuses_by_field(
    keyed: TestClient, lib: Any, blob: bytes
) -> None:
    alice, a_auth = key(lib, "submit", "alice")
    bob, b_auth = key(lib, "submit", "bob")
    _, reader = key(lib, "read", "reader")
    _, admin = key(lib, "admin", "admin")
    _, p = solved(lib, FIVE, blob, owner=alice)
    _, theirs = solved(lib, FIVE, blob, owner=bob)
    url = f"/v1/policies/{p.id}"
    name = f"pilot-{uuid.uuid4().hex[:6]}"
    resp = keyed.patch(url, json={"name": name, "tags": ["b", "a", "b"]}, headers=a_auth)
    assert resp.status_code == 200, resp.text
    assert (resp.json()["name"], resp.json()["version"], resp.json()["tags"]) == (
        name,
        1,
        ["a", "b"],
    )
    assert keyed.get(url, headers=a_auth).json()["tags"] == ["a", "b"]
    # Repeating it changes nothing; an admin may change anyone's, and a new name counts on.
    assert keyed.patch(url, json={"name": name}, headers=a_auth).json()["version"] == 1
    other = keyed.patch(f"/v1/policies/{theirs.id}", json={"name": name}, headers=admin)
    assert other.status_code == 200 and other.json()["version"] == 2
    assert keyed.patch(url, json={"tags": []}, headers=a_auth).json()["tags"] == []

    refused = [
        ({"name": "Bad Name!"}, ["body", "name"], "lowercase letters"),
        ({"name": "x" * 65}, ["body", "name"], "1 to 64 characters"),
        ({"name": ""}, ["body", "name"], "1 to 64 characters"),
        ({"tags": [f"t{i}" for i in range(17)]}, ["body", "tags"], "at most 16"),
        ({"tags": ["ok", "no spaces"]}, ["body", "tags", 1], "lowercase letters"),
        ({"tags": ["y" * 33]}, ["body", "tags", 0], "1 to 32 characters"),
        ({"owner": "me"}, ["body", "owner"], "Extra inputs"),
    ]
    for body, loc, words in refused:
        resp = keyed.patch(url, json=body, headers=a_auth)
        assert resp.status_code == 422, (body, resp.text)
        (error,) = resp.json()["errors"]
        assert error["loc"] == loc and words in error["msg"], (body, error)
    # Another key's policy is absent; published, it is readable but still not theirs to change.
    assert keyed.patch(url, json={"name": "mine"}, headers=b_auth).status_code == 404
    policy_access.publish(p, "admin")
    resp = keyed.patch(url, json={"name": "mine"}, headers=b_auth)
    assert resp.status_code == 403 and "only its owner or an admin" in resp.json()["detail"]
    assert keyed.patch(url, json={"name": "mine"}, headers=reader).status_code == 403  # scope
    assert keyed.get(url, headers=a_auth).json()["name"] == name


# --- the champion alias ------------------------------------------------------------------------


def test_the_champion_alias_follows_the_cases_incumbent(
    client: TestClient, lib: Any, blob: bytes
) -> None:
    case, weak = solved(lib, FIVE, blob, mean=0.5)
    assert client.get(f"/v1/policies/{weak.id}").json()["aliases"] == ["champion"]
    # Another configuration, better by the score: it replaces the incumbent.
    same, strong = solved(lib, FIVE, blob, mean=0.95, hp={"lr": 2e-3})
    assert same.id == case.id

    def champions() -> set[str]:
        return set(ids(client.get("/v1/policies", params={"alias": "champion"}).json()))

    got = {p: client.get(f"/v1/policies/{p.id}").json() for p in (weak, strong)}
    assert got[strong]["aliases"] == ["champion"] and got[weak]["aliases"] == []
    assert got[strong]["case_id"] == got[weak]["case_id"] == case.id
    assert strong.id in champions() and weak.id not in champions()
    # A quarantined case is out of selection: its incumbent is no one's champion meanwhile.
    curation.set_status(lib, lib.get(Case, case.id), status="quarantined", actor="t", reason="t")
    assert client.get(f"/v1/policies/{strong.id}").json()["aliases"] == []
    assert strong.id not in champions()


# --- weights between deployments ---------------------------------------------------------------


@pytest.fixture(scope="module")
def fresh_url() -> Iterator[str]:
    """Another deployment's database, migrated and empty."""
    name = f"cogrl_registry_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    try:
        migrate_database(url)
        yield url
    finally:
        engine_for(url).dispose()
        drop_database(name)


@contextmanager
def app_on(url: str) -> Iterator[TestClient]:
    from app.db import get_session
    from app.main import create_app

    app = create_app()

    def session() -> Iterator[Session]:
        with Session(engine_for(url)) as s:
            yield s

    app.dependency_overrides[get_session] = session
    with TestClient(app, client=("127.0.0.1", 50000)) as c:
        yield c


def test_export_with_weights_then_import_into_a_fresh_database(
    lib: Any, blob: bytes, tmp_path: Path, fresh_url: str
) -> None:
    _, private = solved(lib, FIVE, blob)
    _, public = solved(lib, SEVEN, blob)
    policy_access.publish(public, "admin")
    policy_access.rename(public, "seven-pilot")
    policy_access.set_tags(public, ["prod", "v1-baseline"])
    lib.flush()
    header, *lines = list(exchange.export_lines(lib, with_weights=True))
    assert json.loads(header)["policies"] == len(lines) == 2
    by_id = {json.loads(line)["policy"]["id"]: line for line in lines}
    assert set(by_id) == {private.id, public.id}
    assert "policy" not in json.loads(list(exchange.export_lines(lib))[1])  # not asked: none
    runner = CliRunner()

    def import_(name: str, text_lines: list[str]) -> Any:
        path = tmp_path / name
        path.write_text("\n".join([header, *text_lines]) + "\n")
        return runner.invoke(cli, ["library", "import", str(path), "--database-url", fresh_url])

    # A tampered checksum (or tampered weights) refuses the whole file, naming the policy.
    for field, value in [("sha256", "0" * 64), ("weights", None)]:
        rec = json.loads(by_id[public.id])
        rec["policy"][field] = value or rec["policy"]["weights"][:-8] + "AAAAAAA="
        out = import_("bad.jsonl", [by_id[private.id], json.dumps(rec)])
        said = " ".join(out.output.split())
        assert out.exit_code == 1, said
        assert f"line 3 (case 2): policy.sha256: policy {public.id} (seven-pilot v" in said
        assert "nothing was imported" in said
        with Session(engine_for(fresh_url)) as s:
            assert s.scalars(select(PolicyRecord.id)).all() == []

    out = import_("good.jsonl", lines)
    assert out.exit_code == 0 and "2 policy file(s)" in " ".join(out.output.split()), out.output
    with Session(engine_for(fresh_url)) as s:
        here = {p.name: p for p in s.scalars(select(PolicyRecord))}
        assert set(here) == {"formation-5", "seven-pilot"}
        for p in here.values():
            assert artifact_bytes(s.get(Artifact, p.artifact_id)) == blob  # byte for byte
            assert s.get(Job, p.job_id).purpose == "imported"
        moved = here["seven-pilot"]
        assert (moved.version, moved.tags, moved.published_by) == (
            1,
            ["prod", "v1-baseline"],
            "import",
        )
        assert here["formation-5"].published_at is None  # private there, private here
        # The imported case's incumbent here is that policy: for warm starts and the alias.
        cases = s.scalars(select(Case)).all()
        incumbents = warm_starts.case_policies(s, [c.id for c in cases])
        assert {p.id for p in incumbents.values()} == {p.id for p in here.values()}
        assert registry.standings(s, [moved])[moved.id].aliases == ["champion"]
        job_id = moved.job_id
    with app_on(fresh_url) as c:
        got = c.get(f"/v1/policies/{moved.id}").json()
        assert got["aliases"] == ["champion"] and got["name"] == "seven-pilot"
        assert c.get(f"/v1/policies/{moved.id}/checkpoint").content == blob
        assert c.get(f"/v1/jobs/{job_id}").json()["result"]["policy_id"] == moved.id
        assert c.get(f"/jobs/{job_id}").status_code == 200  # its page renders
    # And the command exports it on again, with the same bytes and checksum.
    again = tmp_path / "again.jsonl"
    out = runner.invoke(
        cli, ["library", "export", str(again), "--with-weights", "--database-url", fresh_url]
    )
    said = " ".join(out.output.split())
    assert out.exit_code == 0 and "exported 2 case(s) and 2 policy file(s)" in said, said
    sums = {json.loads(line)["policy"]["sha256"] for line in again.read_text().splitlines()[1:]}
    assert sums == {json.loads(line)["policy"]["sha256"] for line in lines}


# --- the migration -----------------------------------------------------------------------------


def test_migration_0013_names_and_numbers_the_policies_it_finds(blob: bytes) -> None:
    """Rows made at head, the columns dropped (to 0012) and added again (0013): each policy is named
    from its scenario and numbered by creation time within its name, and new ones count on."""
    from alembic import command

    from app.migrate import alembic_config

    name = f"cogrl_reg_mig_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    cfg = alembic_config(url)
    engine = engine_for(url)
    try:
        command.upgrade(cfg, "head")
        with Session(engine) as s, s.begin():
            made = [solved(s, spec, blob)[1] for spec in (FIVE, FIVE, SEVEN, FIVE)]
            for p, minutes in zip(made, (3, 1, 2, 2)):  # created out of insertion order
                p.created_at = utcnow() - timedelta(minutes=minutes)
            policy_access.rename(made[0], "renamed")  # names are lost with the columns
            policy_access.set_tags(made[0], ["gone"])
            s.flush()
            made_ids = [p.id for p in made]
        with Session(engine) as s, s.begin():  # below 0014 the rows hold their bytes
            moved, _ = to_rows(s, 100)
            assert moved.moved == len(made_ids) and not moved.refused
        command.downgrade(cfg, "0012")
        command.upgrade(cfg, "head")
        with Session(engine) as s, s.begin():
            got = [(p.name, p.version, p.tags) for p in (s.get(PolicyRecord, i) for i in made_ids)]
            assert got == [
                ("formation-5", 1, []),
                ("formation-5", 3, []),
                ("formation-7", 1, []),
                ("formation-5", 2, []),
            ]
            assert solved(s, FIVE, blob)[1].version == 4
    finally:
        engine.dispose()
        drop_database(name)


# --- the client and the command line -----------------------------------------------------------


@pytest.fixture
def alice(keyed: TestClient, lib: Any) -> tuple[str, Callable[[], Client]]:
    """A submit key's id, and a maker of clients that speak with it to the in-process app."""
    issued = keys.create_key(lib, scope="submit", name="alice")

    def client() -> Client:
        return Client("https://testserver", issued.key, transport=keyed._transport, max_retries=1)

    return issued.id, client


def test_the_client_lists_iterates_and_updates(
    alice: tuple[str, Callable[[], Client]], lib: Any, blob: bytes
) -> None:
    owner, make = alice
    api = make()
    made = [solved(lib, FIVE, blob, owner=owner)[1] for _ in range(3)]
    tag = f"c-{uuid.uuid4().hex[:6]}"
    for p in made:
        policy_access.set_tags(p, [tag])
    lib.flush()
    assert {p["id"] for p in api.iter_policies(page_size=1, tag=tag)} == {p.id for p in made}
    assert api.list_policies(tag=tag, limit=2)["next"] is not None
    updated = api.update_policy(made[0].id, name=f"n-{tag}", tags=["x", tag])
    assert (updated["name"], updated["version"], updated["tags"]) == (
        f"n-{tag}",
        1,
        sorted(["x", tag]),
    )
    assert ids(api.list_policies(name=f"n-{tag}")) == [made[0].id]
    with pytest.raises(ValidationError) as bad:
        api.update_policy(made[0].id, name="No")
    assert bad.value.fields == ["name"]
    with pytest.raises(NotFound):
        api.update_policy("f" * 32, tags=[])


def test_cogrl_policies(
    alice: tuple[str, Callable[[], Client]],
    lib: Any,
    blob: bytes,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    owner, make = alice
    case, weak = solved(lib, FIVE, blob, owner=owner, mean=0.5)
    _, strong = solved(lib, FIVE, blob, owner=owner, mean=0.95, hp={"lr": 2e-3})
    policy_access.set_tags(strong, ["best"])
    lib.flush()
    monkeypatch.setattr("worker.cli_api._client", lambda url, key: make())
    monkeypatch.setattr("worker.cli_api.console", Console(width=200, highlight=False))
    runner = CliRunner()
    out = runner.invoke(cli, ["policies", "--alias", "champion", "--json"])
    assert out.exit_code == 0, out.output
    assert strong.id in ids(json.loads(out.output)) and weak.id not in ids(json.loads(out.output))
    out = runner.invoke(cli, ["policies", "--tag", "best", "--name", "formation-5"])
    assert out.exit_code == 0 and strong.id in out.output and weak.id not in out.output
    assert "champion" in out.output and f"v{strong.version}" in out.output and case.id in out.output
    out = runner.invoke(cli, ["policies", "--alias", "best"])
    assert out.exit_code == 1 and "422" in out.output and "alias" in out.output
