"""Weights stay with their owner: a key starts only from its own policies and published
ones, `auto` passes another key's unpublished incumbent over for the next case or for random
weights, the service's own policies are published at birth only when their start was, and only
an admin publishes. In process on the real PostgreSQL test database; tests/test_published_e2e.py
tries the same through real API and worker processes."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.auth import keys
from app.errors import InvalidField
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.library import warm_start as warm_starts
from app.library.control import select_configuration
from app.library.schemas import WarmStartPolicy
from app.models import Artifact, Job, PolicyRecord, RunStatus
from app.policies import service as policy_access
from app.scenarios import service as specs
from tests.conftest import user_selection
from tests.test_act import METRICS, policy_of, pz_body
from tests.test_transfer import FIVE, SEVEN, TINY, Key, solved


def published(policy: PolicyRecord) -> PolicyRecord:
    return policy_access.publish(policy, "admin-key")


def test_auto_passes_over_another_keys_unpublished_policy(lib: Any, blob: bytes) -> None:
    case, policy = solved(lib, FIVE, blob, owner="alice")
    alice, bob = Key("alice"), Key("bob")
    # The owner, an admin (owns every job) and the service (None) start from it.
    for owns in (alice.owns, lambda _owner: True, None):
        sel = select_configuration(lib, SEVEN, hyperparameters=TINY, owns=owns)
        assert sel.warm_start is not None and sel.warm_start.policy_id == policy.id
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY, owns=bob.owns)
    assert sel.warm_start is None
    assert f"passed over case(s) {case.id}" in (sel.warm_start_note or "")
    assert "not published" in (sel.warm_start_note or "") and "random weights" in (
        sel.warm_start_note or ""
    )
    published(policy)
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY, owns=bob.owns)
    assert sel.warm_start is not None and sel.warm_start.policy_id == policy.id
    policy_access.withdraw(policy)
    assert select_configuration(lib, SEVEN, hyperparameters=TINY, owns=bob.owns).warm_start is None


def test_auto_falls_back_to_the_next_case_bob_may_start_from(lib: Any, blob: bytes) -> None:
    """Alice's incumbent is the nearer; a farther case's published policy is the one bob gets,
    and the why names the case passed over."""
    near, _ = solved(lib, SEVEN.replace(n_agents=6), blob, owner="alice")
    far, shared = solved(lib, SEVEN.replace(n_agents=9), blob, owner="carol")
    published(shared)
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY, owns=Key("bob").owns)
    assert [n.case_id for n in sel.neighbours][:2] == [near.id, far.id]
    assert sel.warm_start is not None and sel.warm_start.policy_id == shared.id
    assert sel.warm_start.case_id == far.id
    assert f"passed over case(s) {near.id}" in sel.warm_start.why
    assert f"passed over case(s) {near.id}" in sel.reason  # the job's `why` carries it


def test_naming_another_keys_unpublished_policy_reads_as_naming_none(lib: Any, blob: bytes) -> None:
    _, incumbent = solved(lib, FIVE, blob, owner="alice")
    _, private = solved(lib, FIVE, blob, owner="alice", mean=0.1)
    alice, bob = Key("alice"), Key("bob")

    def ask(policy_id: str, owns: Any) -> Any:
        return select_configuration(
            lib, SEVEN, "crl_cbam", TINY, WarmStartPolicy(policy=policy_id), owns
        )

    def refusal(policy_id: str) -> str:
        with pytest.raises(InvalidField) as err:
            ask(policy_id, bob.owns)
        (problem,) = err.value.errors()
        assert problem["loc"] == ("warm_start", "policy")
        return problem["msg"].replace(policy_id, "ID")

    # Not even as the case's incumbent: the library shares configurations, not weights.
    assert refusal(incumbent.id) == refusal(private.id) == refusal("f" * 32)
    assert ask(private.id, alice.owns).warm_start.policy_id == private.id
    published(incumbent)
    sel = ask(incumbent.id, bob.owns)
    assert sel.warm_start.policy_id == incumbent.id and sel.warm_start.source == "user"
    policy_access.withdraw(incumbent)
    assert refusal(incumbent.id) == refusal("f" * 32)


def finished_policy(db: Any, job: Any, blob: bytes) -> PolicyRecord:
    """One of the job's two runs claimed and finished with a policy, as a worker does (the job
    stays open: only its policy's birth is looked at)."""
    run = job.runs[0]
    assert job_runs.claim_run(db, run.id, "w") is not None
    job_runs.finish_run(
        db, run, RunStatus.SUCCEEDED, metrics=METRICS, policy_blob=blob, env_steps=200, worker="w"
    )
    db.flush()
    return db.query(PolicyRecord).filter(PolicyRecord.run_id == run.id).one()


def service_job(db: Any, purpose: str, start: PolicyRecord | None, owner: str | None = None) -> Any:
    warm = warm_starts.warm_start_of(start, "self_learning", "test") if start is not None else None
    return jobs.insert_job(
        db,
        spec_row=specs.store(db, FIVE),
        selection=user_selection(FIVE, TINY, warm_start=warm),
        budget_env_steps=1000,
        restarts=2,
        seed=0,
        eval_episodes=3,
        purpose=purpose,
        owner=owner,
    )


def test_the_services_policies_are_published_only_when_their_start_was(
    lib: Any, blob: bytes
) -> None:
    """A seed or self-learning job's policy is the library's when it trained from random weights
    or a published policy; one fine-tuned from a key's private policy (a self-learning re-test
    starts where the incumbent did) stays private, or every key could read that key's weights
    through it. A user's, or an admin's online job's, is never published at birth."""
    _, private = solved(lib, FIVE, blob, owner="alice")
    _, public = solved(lib, FIVE, blob, owner="carol")
    published(public)
    born = {
        (purpose, start.id if start else None, owner): finished_policy(
            lib, service_job(lib, purpose, start, owner), blob
        ).published_at
        is not None
        for purpose, start, owner in [
            ("seed", None, None),
            ("self_learning", None, None),
            ("self_learning", public, None),
            ("self_learning", private, None),
            ("online", None, None),
            ("online", None, "alice"),
        ]
    }
    assert list(born.values()) == [True, True, True, False, False, False], born
    # A start whose policy is gone since (ON DELETE SET NULL): the lineage cannot be told.
    job = service_job(lib, "self_learning", public)
    job.warm_start_policy_id = None
    assert not policy_access.born_published(lib, job)


def key(db: Any, scope: str, name: str) -> tuple[str, dict[str, str]]:
    issued = keys.create_key(db, scope=scope, name=name)
    return issued.id, {"Authorization": f"Bearer {issued.key}"}


def test_only_an_admin_publishes_and_published_weights_are_every_keys(
    keyed: TestClient, lib: Any
) -> None:
    # An empty library (lib): the case page must show this policy's case, not a better
    # incumbent another test left for the same scenario.
    db = lib
    alice, a_auth = key(db, "submit", "alice")
    _, b_auth = key(db, "submit", "bob")
    _, admin = key(db, "admin", "admin")
    p = policy_of(db, "crl_cbam", alice)
    body, _ = pz_body(1)
    base = f"/v1/policies/{p.id}"

    def bob_sees() -> dict[str, int]:
        return {
            "get": keyed.get(base, headers=b_auth).status_code,
            "checkpoint": keyed.get(f"{base}/checkpoint", headers=b_auth).status_code,
            "export": keyed.get(f"{base}/export", headers=b_auth).status_code,
            "act": keyed.post(f"{base}/act", json=body, headers=b_auth).status_code,
            "picture": keyed.get(f"{base}/trajectory.png", headers=b_auth).status_code,
        }

    assert set(bob_sees().values()) == {404}
    assert keyed.get(base, headers=a_auth).json()["published"] is False
    case_page = f"/cases/{db.get(Job, p.job_id).result['case']['id']}"
    assert "belongs to another key" in keyed.get(case_page, headers=b_auth).text
    # Neither its owner nor another submitter may publish: the admin scope is the gate.
    for who in (a_auth, b_auth):
        resp = keyed.post(f"{base}/publish", headers=who)
        assert resp.status_code == 403 and "admin" in resp.text
    assert keyed.post(f"/v1/policies/{'0' * 32}/publish", headers=admin).status_code == 404
    resp = keyed.post(f"{base}/publish", headers=admin)
    assert resp.status_code == 200 and resp.json()["published"] is True, resp.text
    stamp = resp.json()["published_at"]
    assert keyed.post(f"{base}/publish", headers=admin).json()["published_at"] == stamp
    seen = bob_sees()
    assert seen["get"] == seen["checkpoint"] == seen["export"] == seen["act"] == 200, seen
    assert seen["picture"] == 404  # this policy's run stored no picture: absent, not hidden
    assert (
        keyed.get(f"{base}/checkpoint", headers=b_auth).content
        == keyed.get(f"{base}/checkpoint", headers=a_auth).content
    )
    page = keyed.get(case_page, headers=b_auth).text  # the dashboard shows it, and says why
    assert 'id="published"' in page and "belongs to another key" not in page
    # Its job stays alice's.
    assert keyed.get(f"/v1/jobs/{p.job_id}", headers=b_auth).status_code == 404
    resp = keyed.post(f"{base}/unpublish", headers=admin)
    assert resp.status_code == 200 and resp.json()["published"] is False
    assert set(bob_sees().values()) == {404}
    assert keyed.get(base, headers=a_auth).status_code == 200


def test_the_client_publishes_with_an_admin_key(keyed: TestClient, db: Any) -> None:
    from cogrl.client import Client, Forbidden

    alice, _ = key(db, "submit", "alice")
    p = policy_of(db, "crl_cbam", alice, exports=False)
    admin = Client(
        "https://testserver", keys.create_key(db, scope="admin").key, transport=keyed._transport
    )
    submitter = Client(
        "https://testserver", keys.create_key(db, scope="submit").key, transport=keyed._transport
    )
    with pytest.raises(Forbidden):
        submitter.publish_policy(p.id)
    assert admin.publish_policy(p.id)["published"] is True
    assert submitter.get_policy(p.id)["published"] is True
    assert admin.unpublish_policy(p.id)["published"] is False


def test_migration_0010_publishes_the_services_chains_from_their_cold_roots(blob: bytes) -> None:
    """Rows made at head, the columns dropped (0009) and added again (0010): the service's seed
    and self-learning policies are published link by link along their warm starts; one that
    started from a key's policy, one whose start was deleted, the key's own and an online job's
    stay private."""
    import hashlib
    import uuid

    from alembic import command
    from sqlalchemy import create_engine
    from sqlalchemy.orm import Session

    from app.migrate import alembic_config
    from tests.conftest import create_database, drop_database

    name = f"cogrl_pub_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    cfg = alembic_config(url)
    engine = create_engine(url)
    try:
        command.upgrade(cfg, "head")
        with Session(engine) as s, s.begin():

            def made(purpose: str, start: PolicyRecord | None, owner: str | None = None) -> str:
                job = service_job(s, purpose, start, owner)
                # Bytes in the row, as written before the store: a downgrade below 0014 needs
                # them there (`cogrl artifacts migrate --reverse`).
                art = Artifact(
                    kind="policy",
                    content=blob,
                    size=len(blob),
                    sha256=hashlib.sha256(blob).hexdigest(),
                    filename="p.pt",
                    media_type="application/octet-stream",
                    job_id=job.id,
                    run_id=job.runs[0].id,
                )
                s.add(art)
                s.flush()
                p = PolicyRecord(
                    run_id=job.runs[0].id,
                    job_id=job.id,
                    spec_id=job.spec_id,
                    algorithm="crl_cbam",
                    hyperparameters=TINY,
                    metrics={},
                    artifact_id=art.id,
                )
                s.add(p)
                s.flush()
                made_by[p.id] = p
                return p.id

            made_by: dict[str, PolicyRecord] = {}
            root = made("seed", None)
            second = made("self_learning", made_by[root])
            third = made("self_learning", made_by[second])
            users = made("online", None, "alice")
            from_users = made("self_learning", made_by[users])
            admins = made("online", None)
            gone = made("self_learning", made_by[root])
            # Its start deleted since: ON DELETE SET NULL leaves the selection naming it.
            s.get(Job, made_by[gone].job_id).warm_start_policy_id = None
        command.downgrade(cfg, "0009")
        command.upgrade(cfg, "head")
        with Session(engine) as s:
            got = {pid: s.get(PolicyRecord, pid).published_by for pid in made_by}
        assert got == {
            root: "service",
            second: "service",
            third: "service",
            users: None,
            from_users: None,
            admins: None,
            gone: None,
        }
    finally:
        engine.dispose()
        drop_database(name)
