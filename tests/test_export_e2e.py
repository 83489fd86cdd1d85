"""Export and act against a live API and worker: the worker writes the files when it makes the
policy, the API serves them and acts with onnxruntime, an older policy is converted by the live
worker on first request, and `cogrl export` (one policy, or --all) does the same from a terminal."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest
from sqlalchemy import delete
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from app.db import engine_for
from app.models import Artifact
from sim.pettingzoo_env import parallel_env
from tests.conftest import Stack, wait_for
from tests.test_export import tiny

pytestmark = pytest.mark.e2e


@contextmanager
def settings_of(**env: str) -> Iterator[None]:
    """This process's settings read with `env` set; put back (environment, then cache) after."""
    from app.settings import get_settings

    saved = {name: os.environ.get(name) for name in env}
    os.environ.update(env)
    get_settings.cache_clear()
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        get_settings.cache_clear()


def drop_exports(stack: Stack, run_id: str) -> None:
    """Make the policy look as if it was made before exports existed."""
    with Session(engine_for(stack.env["DATABASE_URL"])) as session, session.begin():
        session.execute(
            delete(Artifact).where(
                Artifact.run_id == run_id, Artifact.kind.in_(("onnx", "torchscript"))
            )
        )


def test_export_act_and_conversion_live(stack: Stack, tmp_path: Path) -> None:
    body = {
        "preset": "formation-5",
        "algorithm": "maddpg",
        "hyperparameters": tiny("maddpg"),
        "budget": {"env_steps": 200},
        "restarts": 1,
        "eval_episodes": 2,
    }
    job = httpx.post(f"{stack.url}/v1/jobs", json=body, timeout=30).json()
    done = wait_for(
        lambda: (
            (j := httpx.get(f"{stack.url}/v1/jobs/{job['id']}", timeout=10).json())["status"]
            in ("succeeded", "failed")
            and j
        ),
        240,
        0.3,
        "the job",
    )
    assert done["status"] == "succeeded", (done["error"], stack.log("worker")[-3000:])
    pid = done["result"]["policy_id"]
    policy = httpx.get(f"{stack.url}/v1/policies/{pid}", timeout=10).json()

    # The worker wrote both files; the ONNX one says what it is.
    resp = httpx.get(f"{stack.url}{policy['export_urls']['onnx']}", timeout=30)
    assert resp.status_code == 200, resp.text
    model = ort.InferenceSession(resp.content)
    meta = model.get_modelmeta().custom_metadata_map
    assert meta["algorithm"] == "maddpg" and meta["agents"] == "5"
    assert (
        httpx.get(f"{stack.url}{policy['export_urls']['torchscript']}", timeout=30).status_code
        == 200
    )

    # act answers what the file computes on the same PettingZoo observation.
    env = parallel_env("formation-5")
    obs, _ = env.reset(seed=3)
    env_obs = {a: {k: v.tolist() for k, v in o.items()} for a, o in obs.items()}
    out = httpx.post(
        f"{stack.url}/v1/policies/{pid}/act",
        json={"observations": [env_obs], "return_values": True},
        timeout=30,
    )
    assert out.status_code == 200, out.text
    names = sorted(obs, key=lambda a: int(a.split("_")[1]))
    feed = {
        "grid": np.stack([obs[a]["grid"] for a in names])[None],
        "vec": np.stack([obs[a]["vec"] for a in names])[None],
        "adj": np.stack([obs[a]["adj"] for a in names])[None].astype(bool),
    }
    logits = model.run(None, feed)[0]
    assert out.json()["actions"] == logits.argmax(-1).tolist()
    assert np.abs(np.array(out.json()["values"]) - logits).max() < 1e-5
    other = parallel_env("containment-8").reset(seed=0)[0]
    wrong = httpx.post(
        f"{stack.url}/v1/policies/{pid}/act",
        timeout=30,
        json={
            "observations": [{a: {k: v.tolist() for k, v in o.items()} for a, o in other.items()}]
        },
    )
    assert wrong.status_code == 422 and "exactly n = 5" in wrong.json()["message"]

    # An older policy: 202 (and act 409) while the live worker converts it, then the files.
    drop_exports(stack, policy["run_id"])
    first = httpx.get(
        f"{stack.url}/v1/policies/{pid}/export", params={"format": "torchscript"}, timeout=30
    )
    assert first.status_code == 202 and first.headers["retry-after"] == "2", first.text
    wait_for(
        lambda: httpx.get(f"{stack.url}/v1/policies/{pid}/export", timeout=30).status_code == 200,
        120,
        0.5,
        "the worker's conversion",
    )
    assert f"export of policy {pid}: exported" in stack.log("worker")

    # The CLI: --all converts in its own process; one policy downloads through the API.
    from worker.cli import cli

    drop_exports(stack, policy["run_id"])
    runner = CliRunner()
    # --database-url names the stack's database; its artifact store is the one under the
    # stack's data directory, which this process's settings must name too.
    with settings_of(COGRL_DATA_DIR=stack.env["COGRL_DATA_DIR"]):
        res = runner.invoke(cli, ["export", "--all", "--database-url", stack.env["DATABASE_URL"]])
    assert res.exit_code == 0 and f"policy {pid}: exported" in res.output, res.output
    target = tmp_path / "p.onnx"
    res = runner.invoke(
        cli, ["export", pid, "--format", "onnx", "-o", str(target), "--api", stack.url]
    )
    assert res.exit_code == 0 and "wrote" in res.output, res.output
    assert (
        ort.InferenceSession(str(target)).get_modelmeta().custom_metadata_map["spec_hash"]
        == meta["spec_hash"]
    )
    res = runner.invoke(cli, ["export", "0" * 32, "--api", stack.url])
    assert res.exit_code == 1 and "404" in res.output, res.output
