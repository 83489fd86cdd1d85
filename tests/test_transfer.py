"""Policy transfer between cases on real PostgreSQL (each test in a rolled-back transaction, from
an empty library): control proposes the nearest compatible case's policy, the user can name one
or forbid it, incompatible and hidden policies are refused by field, a transfer that hurt is not
proposed again, and self-learning tries the other start."""

from __future__ import annotations

from typing import Any

import pytest

from app.artifacts import service as artifact_store
from app.errors import InvalidField
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.library import proposals
from app.library import warm_start as warm_starts
from app.library.control import select_configuration
from app.library.schemas import WarmStart, WarmStartPolicy
from app.library.scoring import Score
from app.library.service import evidence, file_result, history
from app.models import Case, Job, PolicyRecord
from app.scenarios import service as specs
from learn import registry
from sim.spec import ScenarioSpec
from tests.conftest import TINY_HP, user_selection

FIVE = ScenarioSpec(kind="formation", n_agents=5, n_landmarks=1, map_size=3.0)
SEVEN = FIVE.replace(n_agents=7)
TINY = dict(TINY_HP)


class Key:
    """A viewer that owns the jobs of one key (app.auth.service.Principal's rule for a non-admin key)."""

    def __init__(self, key_id: str) -> None:
        self.key_id = key_id

    def owns(self, owner: str | None) -> bool:
        return owner == self.key_id


def solved(
    db: Any,
    spec: ScenarioSpec,
    blob: bytes,
    *,
    mean: float = 0.9,
    algorithm: str = "crl_cbam",
    hp: dict[str, Any] | None = None,
    owner: str | None = None,
    warm_start: WarmStart | None = None,
) -> tuple[Case, PolicyRecord]:
    """A finished job with a stored policy, filed into the library as the case's result."""
    hp = registry.parse(
        algorithm, {**TINY, **(hp or {})} if algorithm == "crl_cbam" else hp
    ).model_dump()
    selection = user_selection(spec, hp, algorithm, warm_start=warm_start)
    job = jobs.insert_job(
        db,
        spec_row=specs.store(db, spec),
        selection=selection,
        budget_env_steps=1000,
        restarts=3,
        seed=0,
        eval_episodes=3,
        purpose="online",
        owner=owner,
    )
    art = artifact_store.save_artifact(
        db,
        kind="policy",
        content=blob,
        filename="policy.pt",
        media_type="application/octet-stream",
        job_id=job.id,
        run_id=job.runs[0].id,
    )
    policy = PolicyRecord(
        run_id=job.runs[0].id,
        job_id=job.id,
        spec_id=job.spec_id,
        algorithm=algorithm,
        hyperparameters=hp,
        metrics={},
        artifact_id=art.id,
    )
    db.add(policy)
    db.flush()
    job.result = {"policy_id": policy.id}
    result = file_result(db, job, Score(mean, 0.02, 3), {"success_rate": {"mean": 100 * mean}})
    case = db.get(Case, result.case_id)
    db.refresh(case)
    return case, policy


def test_control_starts_from_the_nearest_compatible_cases_policy(lib, blob) -> None:
    case, policy = solved(lib, FIVE, blob)
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY)
    assert sel.source == "case" and sel.warm_start is not None
    ws = sel.warm_start
    assert (ws.policy_id, ws.case_id, ws.job_id, ws.source) == (
        policy.id,
        case.id,
        policy.job_id,
        "case",
    )
    assert f"case {case.id}" in ws.why and "starts from" in sel.reason
    # The job carries it: a column for the lineage, the selection for the provenance.
    job = jobs.create_job(
        lib,
        JobIn(
            task={"kind": "formation", "n_agents": 7, "n_landmarks": 1},
            budget={"env_steps": 1000},
            hyperparameters=TINY,
        ).submission(),
    )
    assert job.warm_start_policy_id == policy.id
    assert job.selection["warm_start"]["policy_id"] == policy.id
    assert job.selection["warm_start_mode"] == "auto"
    # The worker's loader hands it the policy's bytes.
    from worker.runner import warm_start_weights

    assert warm_start_weights(lib, job) == blob


def test_never_trains_from_random_weights_even_with_a_compatible_case(lib, blob) -> None:
    solved(lib, FIVE, blob)
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY, warm_start="never")
    assert sel.warm_start is None and sel.warm_start_mode == "never"
    assert "random weights" in (sel.warm_start_note or "")
    job = jobs.create_job(
        lib,
        JobIn(
            preset="formation-10",
            budget={"env_steps": 1000},
            hyperparameters=TINY,
            warm_start="never",
        ).submission(),
    )
    assert job.warm_start_policy_id is None
    from worker.runner import warm_start_weights

    assert warm_start_weights(lib, job) is None


def skipped_and_refused(lib: Any, policy: PolicyRecord, note: str, refusal: str) -> None:
    """Control does not propose the policy and says why; naming it is a 422 on its field."""
    sel = select_configuration(lib, SEVEN, algorithm="crl_cbam", hyperparameters=TINY)
    assert sel.warm_start is None
    assert note in (sel.warm_start_note or "")
    with pytest.raises(InvalidField, match=refusal) as err:
        select_configuration(
            lib,
            SEVEN,
            algorithm="crl_cbam",
            hyperparameters=TINY,
            warm_start=WarmStartPolicy(policy=policy.id),
        )
    assert err.value.errors()[0]["loc"] == ("warm_start", "policy")


def test_an_incompatible_policy_is_skipped_by_control_and_refused_by_name(lib, blob) -> None:
    _, policy = solved(lib, FIVE, blob, hp={"hidden": 48})
    skipped_and_refused(lib, policy, "hidden (48 there, 32 here)", "hidden")
    # Team-sized learners: neither proposed nor accepted.
    sel = select_configuration(lib, SEVEN, algorithm="maddpg")
    assert sel.warm_start is None and "sized for one team" in (sel.warm_start_note or "")
    with pytest.raises(InvalidField, match="sized for one team"):
        select_configuration(
            lib, SEVEN, algorithm="maddpg", warm_start=WarmStartPolicy(policy=policy.id)
        )


def test_a_policy_of_an_older_observation_is_skipped_and_refused_by_name(lib, blob) -> None:
    """A policy trained before the observation changed (version 1: 14 vector fields) fits no
    network of today's: control does not propose it, and naming it is a 422 that says why."""
    _, policy = solved(lib, FIVE, blob)
    policy.observation = 1
    lib.flush()
    skipped_and_refused(lib, policy, "observation version 1", "trained again")


def test_a_named_policy_must_be_the_askers_or_published(lib, blob) -> None:
    mine, alice, bob = Key("a" * 32), Key("alice"), Key("bob")
    _, incumbent = solved(lib, FIVE, blob, owner="alice")
    # alice's second, worse job on the same case: its policy is not the case's incumbent.
    _, private = solved(lib, FIVE, blob, owner="alice", mean=0.1)
    for viewer, policy, ok in [
        (alice, private, True),
        (bob, private, False),
        (bob, incumbent, False),  # the case's incumbent, yet alice's and unpublished
        (mine, "0" * 32, False),
    ]:
        pid = policy if isinstance(policy, str) else policy.id
        ask = WarmStartPolicy(policy=pid)
        if ok:
            sel = select_configuration(lib, SEVEN, "crl_cbam", TINY, ask, viewer.owns)
            assert sel.warm_start is not None and sel.warm_start.source == "user"
            assert sel.warm_start.policy_id == pid and sel.warm_start_mode == "user"
        else:
            with pytest.raises(InvalidField, match="no policy"):
                select_configuration(lib, SEVEN, "crl_cbam", TINY, ask, viewer.owns)


def test_the_api_names_the_field_of_a_bad_warm_start(client, lib, blob) -> None:
    _, policy = solved(lib, FIVE, blob, hp={"hidden": 48})
    body = {"preset": "formation-5", "budget": {"env_steps": 1000}, "algorithm": "crl_cbam"}
    for warm, field, says in [
        ("sometimes", "warm_start", "'auto' or 'never'"),
        ({"policy": ""}, "warm_start", "at least 1"),
        ({"policy": policy.id}, "warm_start.policy", "hidden"),
        ({"policy": "f" * 32}, "warm_start.policy", "no policy"),
    ]:
        resp = client.post("/v1/jobs", json={**body, "warm_start": warm})
        assert resp.status_code == 422, resp.text
        (problem,) = resp.json()["errors"]
        assert ".".join(map(str, problem["loc"])).startswith(f"body.{field}"), problem
        assert says in problem["msg"], problem
    resp = client.post(
        "/v1/recommendations",
        json={
            **body,
            "warm_start": {"policy": policy.id},
            "hyperparameters": {**TINY, "hidden": 48},
        },
    )
    assert resp.status_code == 200 and resp.json()["warm_start"]["policy_id"] == policy.id


def test_a_transfer_that_hurt_the_case_is_not_proposed_from_it(lib, blob) -> None:
    case, policy = solved(lib, FIVE, blob, mean=0.9)
    warm = warm_starts.warm_start_of(policy, "case", "test", case)
    # The same configuration fine-tuned scored worse on this very case.
    solved(lib, FIVE, blob, mean=0.3, warm_start=warm)
    results = history(lib, case.id)
    assert len(evidence(results)) == 2, "warm and cold results of one configuration pool apart"
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY)
    assert sel.source == "case" and sel.warm_start is None
    assert "better from scratch" in (sel.warm_start_note or "")
    assert all("warm_start" not in r.provenance for r in results[:1])
    assert results[1].provenance["warm_start"]["policy_id"] == policy.id


def test_self_learning_proposes_the_other_start(lib, blob) -> None:
    five, policy = solved(lib, FIVE, blob)
    seven, _ = solved(lib, SEVEN, blob, mean=0.5)
    got = proposals.propose(lib, seven, count=6, budget_env_steps=1000, fixed={}, seed=0)
    moved = [p for p in got if p.source == "transfer"]
    assert len(moved) == 1 and moved[0].warm_start is not None
    assert moved[0].warm_start.policy_id == policy.id and moved[0].warm_start.case_id == five.id
    assert moved[0].hyperparameters == seven.hyperparameters
    # The cycle's job for it starts from the policy.
    from app.self_learning import service as self_learning

    cycle, _ = self_learning.start_cycle(
        lib,
        plan=self_learning.make_plan(None),
        trigger="api",
        actor="test",
    )
    started = {
        c.case_id: lib.get(Job, c.job_id) for c in cycle.candidates if c.source == "transfer"
    }
    # Each case starts from the other's policy (both are compatible neighbours within the radius).
    assert started[seven.id].warm_start_policy_id == policy.id
    assert started[five.id].warm_start_policy_id not in (None, policy.id)


def test_a_run_whose_policy_is_gone_fails_with_the_reason(lib, blob) -> None:
    """The key is SET NULL if the policy's job is ever deleted; the selection still names it, so
    the run fails saying so instead of training from random weights unannounced, and is not
    retried."""
    _, policy = solved(lib, FIVE, blob)
    job = jobs.create_job(
        lib,
        JobIn(preset="formation-10", budget={"env_steps": 1000}, hyperparameters=TINY).submission(),
    )
    assert job.warm_start_policy_id == policy.id
    job.warm_start_policy_id = None  # what ON DELETE SET NULL leaves
    from learn.registry import InvalidRun
    from worker.runner import warm_start_weights

    # InvalidRun: the same run fails the same way on a retry, so the worker fails it at once.
    with pytest.raises(InvalidRun, match=f"warm-start policy {policy.id} no longer exists"):
        warm_start_weights(lib, job)


@pytest.fixture
def radius(monkeypatch: pytest.MonkeyPatch) -> Any:
    """Set COGRL_WARM_START_RADIUS for one test (the settings are cached per process)."""
    from app.settings import get_settings

    def set_to(value: float) -> None:
        monkeypatch.setenv("COGRL_WARM_START_RADIUS", str(value))
        get_settings.cache_clear()

    yield set_to
    monkeypatch.delenv("COGRL_WARM_START_RADIUS", raising=False)
    get_settings.cache_clear()


def test_the_warm_start_looks_past_the_match_radius(lib, blob, radius) -> None:
    """Bench-transfer's containment-10-4m target in its library (formation-5, formation-10 and
    containment-8): containment-8 is 0.37 away, past the match radius, so the configuration is
    the defaults, yet its policy starts the run (28x fewer env steps to 80 %, docs/benchmarks.md)."""
    from sim import preset

    solved(lib, preset("formation-5"), blob)
    solved(lib, preset("formation-10"), blob)
    c8, policy = solved(lib, preset("containment-8"), blob)
    target = preset("containment-10", map_size=4.0)
    sel = select_configuration(lib, target, hyperparameters=TINY)
    assert sel.source == "default" and sel.match_radius == 0.35 and sel.warm_start_radius == 0.5
    assert sel.neighbours[0].case_id == c8.id
    assert sel.match_radius < sel.neighbours[0].distance <= sel.warm_start_radius
    assert sel.warm_start is not None
    assert (sel.warm_start.policy_id, sel.warm_start.case_id) == (policy.id, c8.id)
    assert f"case {c8.id} at distance 0.368" in sel.warm_start.why
    # The same library with the warm start held to the match radius: no policy to start from.
    radius(0.35)
    sel = select_configuration(lib, target, hyperparameters=TINY)
    assert sel.warm_start is None and "within the warm-start radius" in (sel.warm_start_note or "")


def test_a_policy_of_the_other_task_starts_nothing(lib, blob, radius) -> None:
    """However wide the radius, a containment case does not lend its policy to a formation run
    (nor the reverse); one of the same task does."""
    from sim import preset

    radius(1.0)
    solved(lib, preset("containment-8"), blob)
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY)
    assert sel.neighbours and sel.warm_start is None
    c10 = select_configuration(lib, preset("containment-10"), hyperparameters=TINY)
    assert c10.warm_start is not None
    _, policy = solved(lib, FIVE, blob)
    sel = select_configuration(lib, SEVEN, hyperparameters=TINY)
    assert sel.warm_start is not None and sel.warm_start.policy_id == policy.id


def test_the_warm_start_radius_is_at_least_the_match_radius() -> None:
    from pydantic import ValidationError

    from app.settings import Settings

    with pytest.raises(ValidationError, match="warm_start_radius .* must be at least match_radius"):
        Settings(match_radius=0.4, warm_start_radius=0.3)
    assert Settings(match_radius=0.4, warm_start_radius=0.4).warm_start_radius == 0.4
