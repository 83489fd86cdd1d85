"""The job's answer is typed in the schema (a generated client gets types for the selection with
its neighbours, the result and its aggregate, progress and each restart's stop), and stored
records are answered as they were stored: no key added, none dropped."""

from __future__ import annotations

from typing import Any

from fastapi.testclient import TestClient

from app.jobs.schemas import Result, RunOut, SelectionRecord, Stop


def schema_of(client: TestClient) -> dict[str, Any]:
    return client.get("/openapi.json").json()["components"]["schemas"]


def ref(prop: dict[str, Any]) -> str:
    """The model a property names, through a nullable anyOf."""
    found = prop.get("$ref") or next((p["$ref"] for p in prop.get("anyOf", []) if "$ref" in p), "")
    return found.rsplit("/", 1)[-1]


def test_the_schema_types_what_clients_read(client: TestClient) -> None:
    schemas = schema_of(client)
    job = schemas["JobOut"]["properties"]
    assert ref(job["selection"]) == "SelectionRecord" and ref(job["result"]) == "Result"
    selection = schemas["SelectionRecord"]["properties"]
    neighbours = next(p for p in selection["neighbours"]["anyOf"] if p.get("type") == "array")
    assert neighbours["items"]["$ref"].endswith("/NeighbourRecord")
    assert ref(selection["budget"]) == "BudgetRecord" and ref(selection["target"]) == "TargetRecord"
    result = schemas["Result"]["properties"]
    aggregate = next(p for p in result["aggregate"]["anyOf"] if p.get("type") == "object")
    assert aggregate["additionalProperties"]["$ref"].endswith("/Spread")
    assert ref(result["score"]) == "Score" and ref(result["case"]) == "CaseOutcome"
    run = schemas["RunOut"]["properties"]
    assert ref(run["stop"]) == "Stop" and ref(run["latest_evaluation"]) == "Evaluation"
    assert ref(schemas["ProgressOut"]["properties"]["latest_evaluation"]) == "Evaluation"
    assert "success_rate" in schemas["Evaluation"]["properties"]


def test_records_answer_as_stored() -> None:
    stored = {"reason": "target_met", "env_steps": 2400, "a_key_of_a_later_version": [1, 2]}
    assert Stop.model_validate(stored).model_dump(mode="json") == stored
    result = {
        "restarts": [{"restart": 0, "success_rate": 90.0, "stop": {"reason": "plateau"}}],
        "aggregate": {"success_rate": {"mean": 90.0, "std": 0.0}},
        "case": {"id": "c" * 32, "outcome": "first", "reason": "first result"},
    }
    assert Result.model_validate(result).model_dump(mode="json") == result
    imported = {"algorithm": "crl_cbam", "source": "imported", "reason": "weights imported"}
    assert SelectionRecord.model_validate(imported).model_dump(mode="json") == imported
    out = RunOut.model_validate(
        {
            "restart": 0,
            "seed": 1,
            "status": "running",
            "env_steps": 10,
            "updates": 1,
            "attempts": 1,
            "latest_evaluation": {"success_rate": 10.0, "env_steps": 10},
        }
    ).model_dump(mode="json")
    assert out["latest_evaluation"] == {"success_rate": 10.0, "env_steps": 10}


def test_a_job_answers_typed_and_whole(client: TestClient) -> None:
    job = client.post("/v1/jobs", json={"preset": "formation-5", "budget": {"env_steps": 1000}})
    assert job.status_code == 202, job.text
    body = client.get(f"/v1/jobs/{job.json()['id']}").json()
    assert body["selection"]["budget"]["cap"] == 1000 and "why" in body["selection"]
    assert body["result"] is None and body["progress"]["latest_evaluation"] is None
