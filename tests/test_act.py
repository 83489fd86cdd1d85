"""POST /v1/policies/{id}/act and GET /v1/policies/{id}/export in process, with keys on: real tiny
policies exported by the worker's code, acted on from PettingZoo observations and from world
states, compared with torch; bad shapes, NaN, wrong team sizes, unknown and others' policies."""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import numpy as np
import onnxruntime as ort
import pytest
import torch
from fastapi.testclient import TestClient

from app.artifacts import service as artifact_store
from app.artifacts.service import ArtifactKind
from app.auth import keys
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.models import Artifact, PolicyRecord
from learn.training import load_policy
from sim import preset
from sim.observation import observe
from sim.pettingzoo_env import parallel_env
from sim.world import World
from tests.test_export import exported, tiny, trained
from worker.export import store_exports

METRICS = {
    "episodes": 1,
    "success_rate": 0.0,
    "mean_steps": 80.0,
    "mean_reward": -0.5,
    "collisions": 0.0,
    "final_distance": 0.5,
}


def key(db: Any, scope: str) -> tuple[str, dict[str, str]]:
    issued = keys.create_key(db, scope=scope, name=f"act {scope}")
    return issued.id, {"Authorization": f"Bearer {issued.key}"}


def policy_of(db: Any, algorithm: str, owner: str, exports: bool = True) -> PolicyRecord:
    """A job of `owner` trained (for real, tiny) and finished through the state machine, with the
    worker's export files stored as the runner stores them."""
    job = jobs.create_job(
        db,
        JobIn(
            preset="formation-5",
            algorithm=algorithm,
            hyperparameters=tiny(algorithm),
            budget={"env_steps": 200},
            restarts=1,
        ).submission(),
        owner=owner,
    )
    run = job.runs[0]
    assert job_runs.claim_run(db, run.id, "w") is not None
    if exports:
        store_exports(db, exported(algorithm), job.id, run.id)
    job_runs.finish_run(
        db,
        run,
        "succeeded",
        metrics=METRICS,
        curve=[],
        policy_blob=trained(algorithm),
        wall_s=1.0,
        env_steps=200,
        worker="w",
    )
    db.flush()
    return db.query(PolicyRecord).filter(PolicyRecord.run_id == run.id).one()


def pz_body(
    n_envs: int = 2, preset_name: str = "formation-5", **extra: Any
) -> tuple[dict[str, Any], list[dict]]:
    envs = []
    for seed in range(n_envs):
        env = parallel_env(preset_name)
        obs, _ = env.reset(seed=seed)
        envs.append({a: {k: v.tolist() for k, v in o.items()} for a, o in obs.items()})
    return {"observations": envs, **extra}, envs


def stacked(envs: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    names = sorted(envs[0], key=lambda a: int(a.split("_")[1]))
    return tuple(
        np.array([[e[a][k] for a in names] for e in envs], dtype=dt)  # type: ignore[return-value]
        for k, dt in (("grid", np.float32), ("vec", np.float32), ("adj", bool))
    )


def test_act_from_pettingzoo_observations_matches_torch(keyed: TestClient, db: Any) -> None:
    me, auth = key(db, "read")  # `read` acts on its own policies
    p = policy_of(db, "crl_cbam", me)
    body, envs = pz_body(2, return_values=True)
    resp = keyed.post(f"/v1/policies/{p.id}/act", json=body, headers=auth)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    grid, vec, adj = stacked(envs)
    with torch.no_grad():
        q = (
            load_policy(trained("crl_cbam"))
            .net(torch.from_numpy(grid), torch.from_numpy(vec), torch.from_numpy(adj))
            .numpy()
        )
    assert out["actions"] == q.argmax(-1).tolist()
    assert out["values_kind"] == "q_values" and np.abs(np.array(out["values"]) - q).max() < 1e-5
    assert (out["batch"], out["agents"], out["algorithm"]) == (2, 5, "crl_cbam")
    # Another team size: the same file (dynamic agent axis).
    body8, _ = pz_body(1, "containment-8")
    assert np.array(
        keyed.post(f"/v1/policies/{p.id}/act", json=body8, headers=auth).json()["actions"]
    ).shape == (1, 8)


def test_act_from_world_states_observes_them_on_the_server(keyed: TestClient, db: Any) -> None:
    me, auth = key(db, "submit")
    p = policy_of(db, "transfer", me)
    spec = preset("formation-5")
    world = World(spec, 3, seed=4)
    world.reset()
    for _ in range(3):
        world.step(np.random.default_rng(0).integers(0, 5, size=(3, 5)))
    st = world.state
    body = {
        "state": {
            "positions": st.pos.tolist(),
            "landmarks": st.landmarks.tolist(),
            "obstacles": st.obstacles.tolist(),
            "t": st.t.tolist(),
            "last_actions": st.last_action.tolist(),
        },
        "return_values": True,
    }
    resp = keyed.post(f"/v1/policies/{p.id}/act", json=body, headers=auth)
    assert resp.status_code == 200, resp.text
    obs = observe(spec, st)
    with torch.no_grad():
        logits, values = load_policy(trained("transfer")).net(*(torch.from_numpy(a) for a in obs))
    out = resp.json()
    assert out["actions"] == logits.numpy().argmax(-1).tolist() and out["values_kind"] == "logits"
    assert np.abs(np.array(out["values"]) - logits.numpy()).max() < 1e-5
    assert np.abs(np.array(out["state_values"]) - values.numpy()).max() < 1e-5


def test_recurrent_state_goes_out_and_back_in(keyed: TestClient, db: Any) -> None:
    me, auth = key(db, "submit")
    p = policy_of(db, "r_maddpg", me)
    body, _ = pz_body(1)
    first = keyed.post(f"/v1/policies/{p.id}/act", json=body, headers=auth).json()
    h = np.array(first["hidden"])
    assert h.shape[:2] == (1, 5) and np.abs(h).sum() > 0
    second = keyed.post(
        f"/v1/policies/{p.id}/act", json={**body, "hidden": first["hidden"]}, headers=auth
    ).json()
    assert second["hidden"] != first["hidden"]  # the same observation from another state
    bad = keyed.post(
        f"/v1/policies/{p.id}/act", json={**body, "hidden": [[[0.0] * 3] * 5]}, headers=auth
    )
    assert bad.status_code == 422 and "hidden" in bad.json()["message"], bad.text


def test_bad_input_is_refused_naming_what_is_wrong(keyed: TestClient, db: Any) -> None:
    me, auth = key(db, "submit")
    p = policy_of(db, "maddpg", me)
    url = f"/v1/policies/{p.id}/act"
    body, envs = pz_body(1)

    def refused(payload: Any, *words: str, raw: bool = False) -> None:
        kw = (
            {"content": payload, "headers": {**auth, "content-type": "application/json"}}
            if raw
            else {"json": payload, "headers": auth}
        )
        resp = keyed.post(url, **kw)
        assert resp.status_code == 422, resp.text
        msg = resp.json()["message"]
        assert all(w in msg for w in words), msg

    short = json.loads(json.dumps(envs))
    short[0]["agent_2"]["grid"][3] = short[0]["agent_2"]["grid"][3][:8]
    refused({"observations": short}, "observations.0.agent_2.grid.3", "at least 9")
    refused(json.dumps(body).replace("0.0", "NaN", 1), "finite", raw=True)
    missing = {k: v for k, v in envs[0].items() if k != "agent_4"}
    refused({"observations": [missing]}, "adj", "n = 4")
    body8, _ = pz_body(1, "containment-8")
    refused(body8, "exactly n = 5", "got n = 8")  # maddpg's actors are per agent
    refused({}, "exactly one of observations and state")
    refused({"observations": [{}]}, "observations.0", "at least 1")  # no agent: was a 500
    refused(
        {"state": {"positions": [[[0.0, 0.0]] * 5], "landmarks": [[[0.0, 0.0]]], "t": [1, 2]}},
        "state.t",
    )
    refused(
        {"state": {"positions": [[[0.0, 0.0]] * 7], "landmarks": [[[0.0, 0.0]], [[0.0, 0.0]]]}},
        "state.landmarks",
    )
    # The body cap holds (64 KiB): 413 before anything is parsed.
    big, _ = pz_body(8)
    assert keyed.post(url, json=big, headers=auth).status_code == 413


def test_others_and_unknown_policies_are_404_and_export_serves_both_files(
    keyed: TestClient, db: Any
) -> None:
    alice, a_auth = key(db, "submit")
    _, b_auth = key(db, "submit")
    _, admin = key(db, "admin")
    p = policy_of(db, "crl_cbam", alice)
    body, _ = pz_body(1)
    assert keyed.post(f"/v1/policies/{p.id}/act", json=body, headers=b_auth).status_code == 404
    assert keyed.post(f"/v1/policies/{'0' * 32}/act", json=body, headers=a_auth).status_code == 404
    assert keyed.post(f"/v1/policies/{p.id}/act", json=body, headers=admin).status_code == 200
    for fmt in ("onnx", "torchscript"):
        assert (
            keyed.get(
                f"/v1/policies/{p.id}/export", params={"format": fmt}, headers=b_auth
            ).status_code
            == 404
        )
        resp = keyed.get(f"/v1/policies/{p.id}/export", params={"format": fmt}, headers=a_auth)
        assert resp.status_code == 200 and resp.content == getattr(exported("crl_cbam"), fmt)
        assert f"policy-{p.id}." in resp.headers["content-disposition"]
    served = keyed.get(f"/v1/policies/{p.id}/export", headers=a_auth).content  # onnx by default
    assert (
        ort.InferenceSession(served).get_modelmeta().custom_metadata_map["algorithm"] == "crl_cbam"
    )
    bad = keyed.get(f"/v1/policies/{p.id}/export", params={"format": "pickle"}, headers=a_auth)
    assert bad.status_code == 422 and "format" in bad.json()["message"]
    assert (
        keyed.get(f"/v1/policies/{p.id}", headers=a_auth)
        .json()["export_urls"]["onnx"]
        .endswith("format=onnx")
    )


def test_an_older_policy_is_converted_on_request_or_refused(
    keyed: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked: list[str] = []
    monkeypatch.setattr("app.queue.request_export", lambda pid: asked.append(pid) or True)
    me, auth = key(db, "submit")
    p = policy_of(db, "crl_cbam", me, exports=False)
    resp = keyed.get(f"/v1/policies/{p.id}/export", headers=auth)
    assert resp.status_code == 202 and resp.headers["retry-after"] == "2" and asked == [p.id]
    act = keyed.post(f"/v1/policies/{p.id}/act", json=pz_body(1)[0], headers=auth)
    assert act.status_code == 409 and act.headers["retry-after"] == "2"
    # The conversion task's own code, as the worker runs it:
    from worker.export import convert_policy

    assert convert_policy(db, p) == "exported" and convert_policy(db, p) == "present"
    assert keyed.get(f"/v1/policies/{p.id}/export", headers=auth).status_code == 200
    # A policy whose export failed says why, and nothing is asked of the workers.
    q = policy_of(db, "crl_cbam", me, exports=False)
    artifact_store.rewrite_artifact(db, db.get(Artifact, q.artifact_id), b"not a policy")
    db.flush()
    assert convert_policy(db, q) == "refused"
    for resp in (
        keyed.get(f"/v1/policies/{q.id}/export", headers=auth),
        keyed.post(f"/v1/policies/{q.id}/act", json=pz_body(1)[0], headers=auth),
    ):
        assert resp.status_code == 422 and "cannot be exported" in resp.json()["detail"], resp.text
    assert asked == [p.id, p.id]


def test_a_policy_of_an_older_observation_is_refused_with_the_reason(
    keyed: TestClient, db: Any
) -> None:
    """Its ONNX file reads 14 vector fields, today's observation has 16: a 409 that says so, not
    onnxruntime's shape error; the worker's loader and exporter refuse its file the same way."""
    from learn.files import read_policy, write_policy
    from worker.export import NotExportable, export_policy

    me, auth = key(db, "submit")
    p = policy_of(db, "crl_cbam", me)
    assert p.observation == 2
    p.observation = 1
    db.flush()
    resp = keyed.post(f"/v1/policies/{p.id}/act", json=pz_body(1)[0], headers=auth)
    assert resp.status_code == 409, resp.text
    assert "observation version 1" in resp.json()["detail"]
    saved = read_policy(trained("crl_cbam"))
    del saved["observation"]  # as written before the version was recorded
    with pytest.raises(ValueError, match="observation version 1; .* version 2"):
        load_policy(write_policy(saved))
    with pytest.raises(NotExportable, match="trained again"):
        export_policy(write_policy(saved))


def test_a_failure_an_older_exporter_recorded_is_tried_again(
    keyed: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Exporter 1 refused every trained policy with large Q-values; its stored refusals must not
    outlive the fix. One recorded by the current exporter stays final."""
    from app.policies import inference
    from worker.export import convert_policy, has_exports

    asked: list[str] = []
    monkeypatch.setattr("app.queue.request_export", lambda pid: asked.append(pid) or True)
    me, auth = key(db, "submit")
    p = policy_of(db, "crl_cbam", me, exports=False)
    old = {"reason": "the ONNX file does not reproduce the policy on batch 5 x 4 agents"}
    artifact_store.save_artifact(
        db,
        kind=ArtifactKind.EXPORT_ERROR,
        content=json.dumps(old).encode(),  # exporter 1 wrote no revision
        filename=f"export-error-{p.run_id}.json",
        media_type="application/json",
        job_id=p.job_id,
        run_id=p.run_id,
    )
    db.flush()
    assert not has_exports(db, p)
    resp = keyed.get(f"/v1/policies/{p.id}/export", headers=auth)
    assert resp.status_code == 202 and asked == [p.id], resp.text
    assert convert_policy(db, p) == "exported" and convert_policy(db, p) == "present"
    assert (
        keyed.post(f"/v1/policies/{p.id}/act", json=pz_body(1)[0], headers=auth).status_code == 200
    )
    # The current exporter's own refusal is kept: no retry, a 422 that says why.
    q = policy_of(db, "crl_cbam", me, exports=False)
    artifact_store.rewrite_artifact(db, db.get(Artifact, q.artifact_id), b"not a policy")
    db.flush()
    assert convert_policy(db, q) == "refused" and has_exports(db, q)
    stored = artifact_store.newest_run_artifact(db, q.run_id, ArtifactKind.EXPORT_ERROR)
    assert stored is not None
    assert (
        json.loads(artifact_store.artifact_bytes(stored))["exporter"] == inference.EXPORTER_REVISION
    )
    assert convert_policy(db, q) == "present"
    assert keyed.get(f"/v1/policies/{q.id}/export", headers=auth).status_code == 422
    assert asked == [p.id]


def test_the_api_process_never_imports_torch() -> None:
    code = (
        "import sys; from app.main import create_app; import app.policies.inference, app.policies.routes; create_app(); "
        "import onnxruntime; assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_model_cache_keeps_within_its_cap() -> None:
    from app.policies.inference import ModelCache

    onnx = exported("crl_cbam").onnx
    cache = ModelCache(max_bytes=int(len(onnx) * 1.5))
    a = cache.get("a", lambda: onnx)
    assert cache.get("a", lambda: b"never read") is a
    cache.get("b", lambda: onnx)
    assert list(cache.models) == ["b"] and cache.size <= cache.max_bytes


def test_a_served_policy_is_believed_for_its_window_and_visibility_is_still_per_key(
    keyed: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sqlalchemy import event, update

    from app.policies.service import publish, withdraw
    from app.settings import get_settings

    monkeypatch.setenv("COGRL_POLICY_CACHE_S", "60")  # the steps below fit in it anywhere
    get_settings.cache_clear()
    alice, a_auth = key(db, "submit")
    _, b_auth = key(db, "submit")
    p = policy_of(db, "crl_cbam", alice)
    body, _ = pz_body(1)
    act = f"/v1/policies/{p.id}/act"
    reads: list[str] = []

    def watch(_c: Any, _cur: Any, statement: str, *_: Any) -> None:
        if "FROM policies" in statement:
            reads.append(statement)

    event.listen(db.connection(), "before_cursor_execute", watch)
    for _ in range(3):
        assert keyed.post(act, json=body, headers=a_auth).status_code == 200
    assert len(reads) == 1  # read once, then believed
    # Believed, but still checked against each key: another key's unpublished policy is absent.
    assert keyed.post(act, json=body, headers=b_auth).status_code == 404
    # Publishing and withdrawing in this process are seen at once.
    publish(p, "admin")
    db.flush()
    assert keyed.post(act, json=body, headers=b_auth).status_code == 200
    withdraw(p)
    db.flush()
    assert keyed.post(act, json=body, headers=b_auth).status_code == 404
    # Published by another process: seen when the window ends (0 here: every step reads).
    db.execute(
        update(PolicyRecord).where(PolicyRecord.id == p.id).values(published_at=p.created_at)
    )
    assert keyed.post(act, json=body, headers=b_auth).status_code == 404
    monkeypatch.setenv("COGRL_POLICY_CACHE_S", "0")
    get_settings.cache_clear()
    assert keyed.post(act, json=body, headers=b_auth).status_code == 200
    event.remove(db.connection(), "before_cursor_execute", watch)
