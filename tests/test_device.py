"""COGRL_DEVICE and the gpu queue, on a machine without a GPU: the device reaches every learner
(its networks, its optimisers' state, its replayed batches) and changes nothing on the CPU; a
device that cannot train is refused before anything runs; a job on device gpu goes to the gpu
queue, from the API, a requeue and the reaper alike, and is trained by a worker that consumes
only that queue, which leaves the job queue's runs alone. What runs on a real GPU is not
measured here (docs/decisions.md, "A gpu queue")."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch
from pydantic import ValidationError

from app import queue
from app.errors import InvalidField
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.settings import Settings, get_settings
from learn import registry
from learn.common import InvalidDevice, TensorState, TrainingLoop, resolve_device
from learn.files import read_policy
from learn.training import train
from sim import preset
from tests.conftest import ROOT, TINY_HP, Stack, new_stack, wait_for

ALGORITHMS = sorted(registry.ALGORITHMS)
EXTRA: dict[str, dict[str, Any]] = {"r_maddpg": {"seq_len": 4}, "transfer": {"rollout_steps": 25}}
CPU = torch.device("cpu")


def tiny(algorithm: str) -> dict[str, Any]:
    fields = registry.get(algorithm).params.model_fields
    return {k: v for k, v in TINY_HP.items() if k in fields} | EXTRA.get(algorithm, {})


def weights(blob: bytes) -> dict[str, torch.Tensor]:
    return read_policy(blob)["state_dict"]


# --- learn: the device as an argument ----------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_cpu_given_explicitly_trains_the_default_weights(algorithm: str) -> None:
    """device="cpu" (and torch.device("cpu")) is the default: the same seed, the same weights
    and the same curve. (That they are the weights from before the setting existed was shown
    once, by digests of 14 runs, when it was added.)"""
    spec = preset("formation-5")
    default = train(spec, algorithm, tiny(algorithm), 300, seed=1)
    named = train(spec, algorithm, tiny(algorithm), 300, seed=1, device="cpu")
    given = train(spec, algorithm, tiny(algorithm), 300, seed=1, device=CPU)
    assert default.updates > 0
    for other in (named, given):
        a, b = weights(default.policy_blob), weights(other.policy_blob)
        assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
        drop = ("wall_s",)
        assert [{k: v for k, v in p.items() if k not in drop} for p in default.curve] == [
            {k: v for k, v in p.items() if k not in drop} for p in other.curve
        ]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_network_and_replayed_batch_is_on_the_device(
    algorithm: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What the loop checkpoints (networks, target networks, optimisers, a recurrent state) and
    every tensor the trainer makes from NumPy (each step's observation, each replayed batch) is on
    the device asked for, which reached the helpers as that device, never as None."""
    module = sys.modules[registry.get(algorithm).trainer().__name__]
    if algorithm == "r_maddpg":  # its loop and updates are MADDPG's
        module = sys.modules[registry.get("maddpg").trainer().__name__]
    objects: dict[str, Any] = {}
    real_init = TrainingLoop.__init__

    def keep(self: TrainingLoop, *args: Any, **kwargs: Any) -> None:
        real_init(self, *args, **kwargs)
        objects.update(self.objects)
        assert self.device == CPU

    made: list[tuple[str, torch.device | None, list[torch.Tensor]]] = []

    def spy(name: str, real: Any) -> Any:
        def call(*args: Any) -> Any:
            out = real(*args)
            asked = args[0] if name == "on_device" else args[1] if len(args) > 1 else None
            made.append((name, asked, list(out)))
            return out

        return call

    monkeypatch.setattr(TrainingLoop, "__init__", keep)
    for name in ("obs_tensors", "on_device"):
        monkeypatch.setattr(module, name, spy(name, getattr(module, name)))
    out = train(preset("formation-5"), algorithm, tiny(algorithm), 300, seed=1, device=CPU)
    assert out.updates > 0

    modules = {k: o for k, o in objects.items() if isinstance(o, torch.nn.Module)}
    assert len(modules) >= (1 if algorithm == "transfer" else 2)  # a target beside each replay net
    for key, m in modules.items():
        assert all(t.device == CPU for t in (*m.parameters(), *m.buffers())), key
    optimisers = [o for o in objects.values() if isinstance(o, torch.optim.Optimizer)]
    assert optimisers
    for opt in optimisers:
        moments = [
            t for s in opt.state.values() for k, t in s.items() if k != "step"
        ]  # Adam keeps its step count on the CPU on every device
        assert moments and all(t.device == CPU for t in moments)
    for o in objects.values():
        if isinstance(o, TensorState):
            assert o.value.device == CPU
    assert {name for name, _, _ in made} == {"obs_tensors", "on_device"}
    assert all(asked == CPU for _, asked, _ in made), {str(a) for _, a, _ in made}
    assert all(t.device == CPU for _, _, tensors in made for t in tensors)
    assert all(t.device == CPU for t in weights(out.policy_blob).values())


# Unusable here whatever the machine: "cuda" only where it has no GPU, and the index one past
# the GPUs it has.
UNUSABLE = ["meta", "mps", "gpu", "cpu:x", "", f"cuda:{torch.cuda.device_count()}"] + (
    [] if torch.cuda.is_available() else ["cuda"]
)


@pytest.mark.parametrize("device", UNUSABLE)
def test_a_device_that_cannot_train_is_refused_before_anything_runs(
    device: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    built: list[str] = []
    monkeypatch.setattr(registry, "parse_for_run", lambda *a: built.append("parsed"))
    with pytest.raises(InvalidDevice, match="device") as refused:
        train(preset("formation-5"), "crl_cbam", tiny("crl_cbam"), 300, seed=1, device=device)
    assert built == []  # refused first: no hyperparameters parsed, no network built
    assert "cpu, cuda or cuda:N" in str(refused.value) or "CUDA device" in str(refused.value)


def test_resolve_device_names_what_this_machine_has() -> None:
    assert resolve_device("cpu") == CPU and resolve_device(CPU) == CPU
    if torch.cuda.device_count() == 0:
        with pytest.raises(InvalidDevice, match="sees no CUDA device"):
            resolve_device("cuda")
    else:
        assert resolve_device("cuda") == torch.device("cuda", 0)
        with pytest.raises(InvalidDevice, match="CUDA device"):
            resolve_device(f"cuda:{torch.cuda.device_count()}")


def test_trainers_make_their_tensors_on_the_device() -> None:
    """A tensor made by a factory without a device lands on the CPU, and on a GPU meets the
    device's tensors mid-run: each one in the learners names its device. Modules' constructors
    are exempt (built on the CPU, moved with their module)."""
    factories = {"zeros", "ones", "empty", "full", "eye", "arange", "rand", "randn", "randint"}
    factories |= {"randperm", "tensor", "linspace", "as_tensor"}
    files = [ROOT / "learn" / "common.py", ROOT / "learn" / "nets.py"]
    files += sorted((ROOT / "learn").glob("*/trainer.py"))
    found = []
    for path in files:
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef) or fn.name == "__init__":
                continue
            for node in ast.walk(fn):
                f = getattr(node, "func", None)
                if (
                    isinstance(node, ast.Call)
                    and isinstance(f, ast.Attribute)
                    and isinstance(f.value, ast.Name)
                    and f.value.id == "torch"
                    and f.attr in factories
                    and not {k.arg for k in node.keywords} & {"device", None}
                ):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} torch.{f.attr}")
    assert found == []


# --- settings ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "device"),
    [("cpu", "cpu"), ("cuda", "cuda"), ("cuda:1", "cuda:1"), (" CUDA:0", "cuda:0")],
)
def test_cogrl_device_takes_cpu_cuda_and_cuda_n(
    value: str, device: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COGRL_DEVICE", value)
    assert Settings().device == device


@pytest.mark.parametrize("value", ["meta", "gpu", "cuda:", "cuda:x", "cuda:-1", "mps", ""])
def test_cogrl_device_refuses_anything_else_naming_the_setting(
    value: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COGRL_DEVICE", value)
    with pytest.raises(ValidationError, match="COGRL_DEVICE must be cpu, cuda or cuda:N"):
        Settings()


def test_the_gpu_queue_is_on_where_runs_are_routed_there(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COGRL_QUEUE", "q")
    s = Settings()
    assert s.device == "cpu" and s.route_runs == "cpu" and s.gpu_queue is False
    assert (s.run_queue("cpu"), s.run_queue("gpu"), s.run_queues) == ("q", "q-gpu", ("q", "q-gpu"))
    monkeypatch.setenv("COGRL_ROUTE_RUNS", "gpu")
    assert Settings().gpu_queue is True
    monkeypatch.setenv("COGRL_GPU_QUEUE", "false")
    with pytest.raises(ValidationError, match="COGRL_ROUTE_RUNS=gpu"):
        Settings()


# --- jobs: the device field and the queue its runs go to -----------------------------------------


@pytest.fixture
def sent(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str | None]]:
    """(run id, queue) of every run sent to the broker (none really)."""
    out: list[tuple[str, str | None]] = []
    monkeypatch.setattr(queue, "dispatch", lambda run_id, to=None: out.append((run_id, to)) or True)
    return out


def settings_with(monkeypatch: pytest.MonkeyPatch, **env: str) -> Settings:
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    get_settings.cache_clear()
    return get_settings()


@pytest.fixture(autouse=True)
def fresh_settings() -> Any:
    yield
    get_settings.cache_clear()


def test_a_gpu_job_without_a_gpu_queue_is_refused_naming_the_field(client: Any, db: Any) -> None:
    body = {"preset": "formation-5", "budget": {"env_steps": 1000}, "device": "gpu"}
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 422, resp.text
    assert "device" in resp.json()["message"] and "COGRL_GPU_QUEUE" in resp.json()["message"]
    with pytest.raises(InvalidField) as refused:
        jobs.create_job(db, JobIn.model_validate(body).submission())
    assert refused.value.errors()[0]["loc"] == ("device",)
    recommended = client.post("/v1/recommendations", json=body)  # checked as a job's would be
    assert recommended.status_code == 422
    body["device"] = "cpu"
    assert "device" in client.post("/v1/recommendations", json=body).json()["ignored"]


def test_a_gpu_job_goes_to_the_gpu_queue_and_says_so(
    client: Any, db: Any, sent: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = settings_with(monkeypatch, COGRL_GPU_QUEUE="true")
    body = {"preset": "formation-5", "budget": {"env_steps": 1000}, "restarts": 2}
    gpu = client.post("/v1/jobs", json=body | {"device": "gpu"})
    cpu = client.post("/v1/jobs", json=body)
    assert gpu.status_code == cpu.status_code == 202, (gpu.text, cpu.text)
    assert gpu.json()["device"] == "gpu" and cpu.json()["device"] == "cpu"
    assert client.get(f"/v1/jobs/{gpu.json()['id']}").json()["device"] == "gpu"
    queues = {to for _, to in sent}
    assert len(sent) == 4 and queues == {settings.queue, settings.gpu_queue_name}
    assert settings.gpu_queue_name == f"{settings.queue}-gpu"


def test_routing_every_run_to_gpu_covers_the_services_own_jobs(
    db: Any, sent: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = settings_with(monkeypatch, COGRL_ROUTE_RUNS="gpu")
    job = jobs.create_job(db, JobIn(preset="formation-5", budget={"env_steps": 1000}).submission())
    asked_cpu = jobs.create_job(
        db, JobIn(preset="formation-5", budget={"env_steps": 1000}, device="cpu").submission()
    )
    seeded = jobs.seed_jobs(
        db,
        presets=["formation-5"],
        algorithms=["crl_cbam"],
        env_steps=1000,
        restarts=1,
        eval_episodes=5,
    )
    assert (job.device, asked_cpu.device) == ("gpu", "cpu")
    assert seeded and {j.device for j in seeded} == {"gpu"}
    jobs.send_runs(db, [r.id for j in (job, asked_cpu) for r in j.runs])
    assert [to for _, to in sent] == [settings.gpu_queue_name, settings.queue]


def test_the_reaper_sends_a_lost_run_to_its_jobs_queue(
    db: Any, sent: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The queue is the job's, not the sender's settings: a reaper without COGRL_GPU_QUEUE sends
    a gpu job's unsent run to the gpu queue (a worker's requeue sends through the same
    app.jobs.service.send_runs)."""
    from worker.tasks import reap_once

    settings_with(monkeypatch, COGRL_GPU_QUEUE="true")
    job = jobs.create_job(
        db, JobIn(preset="formation-5", budget={"env_steps": 1000}, device="gpu").submission()
    )
    settings = settings_with(monkeypatch, COGRL_GPU_QUEUE="false")  # the reaper's own settings
    monkeypatch.setattr("app.jobs.runs.undispatched_runs", lambda session: list(job.runs))
    monkeypatch.setattr(queue, "held_runs", lambda: None)
    assert reap_once(db, judge_silence=False)["sent"] == 1
    assert sent == [(job.runs[0].id, settings.gpu_queue_name)]


# --- real processes: a worker on the gpu queue alone ---------------------------------------------


def tiny_job(**extra: Any) -> dict[str, Any]:
    return {
        "preset": "formation-5",
        "algorithm": "crl_cbam",
        "hyperparameters": tiny("crl_cbam"),
        "budget": {"env_steps": 300},
        "eval_episodes": 2,
        **extra,
    }


def queued_run_ids(stack: Stack, name: str) -> set[str]:
    import redis

    r = redis.Redis.from_url(stack.env["BROKER_URL"])
    return {rid for raw in r.lrange(name, 0, -1) if (rid := queue._run_id_of(json.loads(raw)))}


@pytest.mark.e2e
def test_a_gpu_queue_worker_trains_gpu_jobs_and_leaves_cpu_jobs(tmp_path: Path) -> None:
    with new_stack(tmp_path, COGRL_GPU_QUEUE="true") as stack:
        stack.start_api()
        # `cogrl worker --queue gpu`, on the CPU (this machine has no GPU): the gpu queue alone.
        argv = [sys.executable, "-m", "worker.cli", "worker", "--queue", "gpu", "--device", "cpu"]
        stack.start("gpu-worker", argv)
        wait_for(lambda: "ready." in stack.log("gpu-worker"), 90, what="the gpu worker")
        cpu = httpx.post(f"{stack.url}/v1/jobs", json=tiny_job(), timeout=30).json()
        gpu = httpx.post(f"{stack.url}/v1/jobs", json=tiny_job(device="gpu"), timeout=30).json()
        assert (cpu["device"], gpu["device"]) == ("cpu", "gpu")

        def over() -> dict[str, Any] | None:
            j = httpx.get(f"{stack.url}/v1/jobs/{gpu['id']}", timeout=10).json()
            return j if j["status"] in ("succeeded", "failed", "cancelled") else None

        done = wait_for(over, 240, 0.3, "the gpu job to finish")
        assert done["status"] == "succeeded", (done["error"], stack.log("gpu-worker")[-3000:])
        assert " on cpu, schedules over " in stack.log("gpu-worker")
        left = httpx.get(f"{stack.url}/v1/jobs/{cpu['id']}", timeout=10).json()
        assert left["status"] == "queued" and left["progress"]["runs"][0]["attempts"] == 0
        cpu_queue = stack.env["COGRL_QUEUE"]
        run_ids = queued_run_ids(stack, cpu_queue)
        assert len(run_ids) == 1  # the cpu job's run waits in the job queue, untouched
        assert queued_run_ids(stack, f"{cpu_queue}-gpu") == set()


@pytest.mark.e2e
def test_a_worker_refuses_to_start_on_a_device_it_lacks(tmp_path: Path) -> None:
    """Celery started directly, and `cogrl worker --queue gpu`, which asks for cuda when
    COGRL_DEVICE is unset: both stop at once, naming the setting and why."""
    if torch.cuda.device_count():
        pytest.skip("this machine has a GPU")
    with new_stack(tmp_path) as stack:
        gpu_queue = f"{stack.env['COGRL_QUEUE']}-gpu"
        argv = [
            sys.executable,
            "-m",
            "celery",
            "-A",
            "worker.celery_app",
            "worker",
            "-Q",
            gpu_queue,
        ]
        proc = stack.start(
            "cuda-worker", [*argv, "--without-mingle", "--without-gossip"], {"COGRL_DEVICE": "cuda"}
        )
        assert proc.wait(120) != 0
        assert "COGRL_DEVICE=cuda: device 'cuda': this process sees no CUDA device" in stack.log(
            "cuda-worker"
        )
        env = {k: v for k, v in stack.env.items() if k != "COGRL_DEVICE"}
        cli = subprocess.run(
            [sys.executable, "-m", "worker.cli", "worker", "--queue", "gpu"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert cli.returncode == 2 and "sees no CUDA device" in cli.stdout + cli.stderr
